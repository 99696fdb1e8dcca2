"""Local training of one vehicle; each strategy's client side comes in as `ClientHooks`.

Paper recipe by default: cross-entropy ignoring 255, Adam (0.9, 0.999), weight decay 1e-4,
batch 8, lr 3e-4.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import FedrcError, UsageError
from ..maths.labels import IGNORE
from ..maths.option_values import integer, number
from ..strategies import ClientHooks, ClientOutput
from .frames import Sample, VehicleFrames, augment, to_tensors


@dataclass(frozen=True)
class TrainConfig:
    """Local training of one vehicle (the paper's recipe by default)."""

    input_size: tuple[int, int] | None = None  # None: the model's, from the base checkpoint
    batch_size: int = 8
    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    local_epochs: int | None = None  # tau_1 as epochs (the default, 1) ...
    local_steps: int | None = None  # ... or as optimizer steps
    flip: bool = False
    crop: bool = False
    cache_frames: int = 512
    optimizer: str = "adam"  # the paper's; "sgd" for the algorithms' textbook settings

    def __post_init__(self) -> None:
        if self.local_epochs is not None and self.local_steps is not None:
            raise UsageError("give one of --local-epochs and --local-steps, not both")
        if self.local_epochs is None and self.local_steps is None:
            object.__setattr__(self, "local_epochs", 1)
        if (self.local_epochs or self.local_steps or 0) < 1:
            raise UsageError("--local-epochs / --local-steps must be at least 1")
        if self.optimizer not in ("adam", "sgd"):
            raise UsageError("--optimizer must be adam or sgd")
        integer("--batch-size", self.batch_size, 1)
        integer("--cache-frames", self.cache_frames, 0)
        number("--lr", self.lr, 0.0, low_open=True)
        number("--weight-decay", self.weight_decay, 0.0)
        for i, beta in enumerate(self.betas):
            number(f"Adam beta{i + 1}", beta, 0.0, 1.0)

    def to_json(self) -> dict[str, object]:
        return {"input_size": list(self.input_size) if self.input_size else None,
                "batch_size": self.batch_size,
                "lr": self.lr, "betas": list(self.betas), "weight_decay": self.weight_decay,
                "local_epochs": self.local_epochs, "local_steps": self.local_steps,
                "flip": self.flip, "crop": self.crop, "optimizer": self.optimizer,
                "loss": "cross_entropy(ignore_index=255)"}


@dataclass
class TrainResult:
    """A vehicle's trained tensors, its optimizer steps, mean task loss, and what its
    strategy's client side produced (new state, contributions to the edge)."""

    state: dict[str, torch.Tensor]
    steps: int
    loss: float
    client: ClientOutput = field(default_factory=ClientOutput)
    step_losses: list[float] = field(default_factory=list)  # the task loss of every step
    seconds: float = 0.0  # wall time of the steps
    start_loss: float | None = None  # the task loss on every frame before the first step


def planned_steps(frames: int, cfg: TrainConfig) -> int:
    """Optimizer steps ``batches`` yields for a vehicle of ``frames`` frames (for progress
    totals): tau_1 steps, or per epoch the full batches, plus the remainder as a batch of its
    own when it holds two frames or more (one frame joins the batch before it)."""
    if cfg.local_steps is not None:
        return cfg.local_steps
    full, rest = divmod(frames, cfg.batch_size)
    per_epoch = full + (1 if rest >= 2 or (rest == 1 and full == 0) else 0)
    return per_epoch * (cfg.local_epochs or 1)


def batches(frames: VehicleFrames, cfg: TrainConfig, rng: np.random.Generator,
            ) -> Iterator[list[Sample]]:
    """Batches for tau_1 epochs or tau_1 steps (epochs repeat as needed)."""
    steps = epochs = 0
    while True:
        for batch in _epoch_batches(frames, cfg, rng):
            yield batch
            steps += 1
            if cfg.local_steps is not None and steps >= cfg.local_steps:
                return
        if steps == 0:
            raise FedrcError("a vehicle has no training frames")
        epochs += 1
        if cfg.local_epochs is not None and epochs >= cfg.local_epochs:
            return


def _epoch_batches(frames: VehicleFrames, cfg: TrainConfig, rng: np.random.Generator,
                   ) -> Iterator[list[Sample]]:
    """One epoch. A last batch of one frame joins the one before (BatchNorm needs two
    samples); a lone frame is paired with a flipped copy of itself."""
    batch: list[Sample] = []
    pending: list[Sample] | None = None
    for s in frames.epoch(rng):
        batch.append(augment(s, rng, cfg.flip, cfg.crop))
        if len(batch) == cfg.batch_size:
            if pending is not None:
                yield pending
            pending, batch = batch, []
    if pending is not None and len(batch) == 1:
        pending, batch = pending + batch, []
    for b in (pending, batch):
        if b:
            yield b if len(b) > 1 else b + [augment(b[0], rng, True, False)]


def make_optimizer(params: Iterable[torch.Tensor], cfg: TrainConfig) -> torch.optim.Optimizer:
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, betas=cfg.betas,
                                weight_decay=cfg.weight_decay)
    return torch.optim.SGD(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def local_update(
    model: nn.Module,
    task_losses: Iterable[Callable[[], torch.Tensor]],
    cfg: TrainConfig,
    hooks: ClientHooks,
    on_step: Callable[[], None] | None = None,
) -> TrainResult:
    """tau_1 optimizer steps of one client, with its strategy's client hooks, on any model.

    ``task_losses`` yields one closure a step, computing that batch's task loss (forward
    pass included). ``model`` holds w_start on entry and w_k on return.
    """
    params: dict[str, torch.Tensor] = dict(model.named_parameters())
    opt = make_optimizer(params.values(), cfg)
    steps, total = 0, 0.0
    losses: list[float] = []
    t0 = time.perf_counter()
    for task_loss in task_losses:
        task = task_loss()
        extra = hooks.extra_loss(params)
        loss = task if extra is None else task + extra
        opt.zero_grad(set_to_none=True)
        loss.backward()
        hooks.after_backward(params)
        opt.step()
        steps += 1
        if on_step is not None:
            on_step()
        losses.append(float(task.detach()))
        total += losses[-1]
        if not math.isfinite(total):
            raise FedrcError("training diverged (non-finite loss); lower --lr")
    if steps == 0:
        raise FedrcError("a client took no training step")
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return TrainResult(state, steps, total / steps,
                       hooks.finish({k: state[k] for k in params}, steps), losses,
                       time.perf_counter() - t0)


def train_vehicle(
    model: nn.Module,
    frames: VehicleFrames,
    cfg: TrainConfig,
    hooks: ClientHooks,
    seed: int,
    device: torch.device,
    on_step: Callable[[], None] | None = None,
    measure_start: bool = False,
) -> TrainResult:
    """Train a segmentation ``model`` (holding w_start) on one vehicle's frames; with
    ``measure_start``, first measure its task loss on all of them (q-FFL's F_k)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    weight = None if hooks.class_weights is None else hooks.class_weights.to(device)
    use_amp = device.type == "cuda"
    start = start_loss(model.to(device), frames, weight, device) if measure_start else None
    model.train()

    def closures() -> Iterator[Callable[[], torch.Tensor]]:
        for batch in batches(frames, cfg, rng):
            x, y = to_tensors(batch)
            x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)

            def task(x: torch.Tensor = x, y: torch.Tensor = y) -> torch.Tensor:
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
                    logits = model(x)
                return task_loss(logits.float(), y, weight)

            yield task

    result = local_update(model, closures(), cfg, hooks, on_step)
    return replace(result, start_loss=start) if measure_start else result


def start_loss(model: nn.Module, frames: VehicleFrames, weight: torch.Tensor | None,
               device: torch.device, batch_size: int = 8) -> float:
    """The task loss of ``model`` in eval mode on every frame, unaugmented, as the mean over
    all valid pixels (a frame with more labelled pixels counts more, as in training)."""
    model.eval()
    total, pixels = 0.0, 0
    samples = list(frames.epoch(np.random.default_rng(0)))
    with torch.no_grad():
        for i in range(0, len(samples), batch_size):
            x, y = to_tensors(samples[i:i + batch_size])
            x, y = x.to(device), y.to(device)
            valid = int((y != IGNORE).sum())
            if valid:
                total += float(task_loss(model(x).float(), y, weight)) * valid
                pixels += valid
    if pixels == 0:
        raise FedrcError("a vehicle has no labelled pixel to measure its start loss on")
    return total / pixels


def task_loss(logits: torch.Tensor, y: torch.Tensor, weight: torch.Tensor | None
              ) -> torch.Tensor:
    """Cross-entropy over non-ignored pixels; FedIR weighs each pixel by w(y)."""
    if weight is None:
        return F.cross_entropy(logits, y, ignore_index=IGNORE)
    per_pixel = F.cross_entropy(logits, y, ignore_index=IGNORE, reduction="none")
    valid = y != IGNORE
    w = weight[torch.where(valid, y, 0)] * valid
    return (per_pixel * w).sum() / valid.sum().clamp_min(1)
