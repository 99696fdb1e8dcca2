"""A model from a checkpoint, checked as every command that runs it needs: the header's
model (its input size bounded by the memory it implies), the file's tensors that model's,
every value finite, BatchNorm variances non-negative, and the signature verified (refused
when it fails, roster or not; with a roster, the signer must be the key registered for the
checkpoint's id). ``evaluate``, ``predict`` and ``export`` load through here."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import FedrcError

if TYPE_CHECKING:
    import torch

    from ..formats.checkpoint import Checkpoint
    from ..formats.header import Header
    from ..formats.signing import Roster
    from .deeplab import DeepLabV3Plus

# 2048 x 2048: four times a full Cityscapes frame. Activations grow with the input's area
# (the tiny model at 8192 x 8192 took 5 GB before its first output).
MAX_INPUT_PIXELS = 2048 * 2048


@dataclass(frozen=True)
class LoadedModel:
    """The checkpoint's header, its sha256 (from the signature pass) and its model."""

    header: Header
    sha256: str
    model: DeepLabV3Plus


def check_input_size(where: str, size: list[int] | tuple[int, ...],
                     max_pixels: int = MAX_INPUT_PIXELS,
                     error: type[FedrcError] = FedrcError) -> tuple[int, int]:
    """A model input size ``[H, W]`` whose area is at most ``max_pixels`` (``where`` names
    the file, or the option, that gave it)."""
    h, w = int(size[0]), int(size[1])
    if h * w > max_pixels:
        raise error(f"{where}: {h}x{w} is {h * w} pixels, over the limit of {max_pixels} "
                    "(activations grow with the area)")
    return h, w


def check_model_values(where: str, tensors: dict[str, torch.Tensor]) -> None:
    """Every floating-point model tensor finite, every BatchNorm running variance >= 0
    (an average of squares: a negative one is forged)."""
    import torch

    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise FedrcError(f"{where}: tensor {name!r} has non-finite values")
        if name.endswith("running_var") and t.numel() and float(t.min()) < 0:
            raise FedrcError(f"{where}: tensor {name!r} has a negative running variance")


def load_checkpoint_model(path: str | Path, roster: Roster | None = None,
                          max_pixels: int = MAX_INPUT_PIXELS) -> LoadedModel:
    """Open, verify and check a checkpoint, and build its model with its weights."""
    from ..formats.checkpoint import STATE_PREFIX, open_checkpoint
    from ..formats.signing import CLOUD_ID, require_valid
    from . import build_model

    with open_checkpoint(path) as ck:
        where = str(ck.path)
        check_model_fit(ck)
        check_input_size(f"{where}: model.input_size", ck.header.model.input_size,
                         max_pixels)
        sha, check = ck.hash_and_verify()
        require_valid(where, check)
        if roster is not None:  # a global is the cloud's, whatever id it claims
            roster.check(where, CLOUD_ID if ck.header.kind == "global" else ck.header.id,
                         check)
        tensors = {n: ck.read(n) for n in ck.model_names}
        header = ck.header
    check_model_values(where, tensors)
    model = build_model(header.model.name, header.model.num_classes)
    model.load_state_dict({k: v for k, v in tensors.items() if not k.startswith(STATE_PREFIX)})
    return LoadedModel(header, sha, model)


def check_model_fit(ck: Checkpoint) -> None:
    """The header names a known model with its label space's class count, and the file's
    model tensors are exactly that model's (names, shapes, kinds of dtype). Here, in the
    models' layer, so that the file formats below it never import a model."""
    from . import check_model_header, check_model_tensors, tensor_specs

    m = ck.header.model
    check_model_header(str(ck.path), m)
    check_model_tensors(str(ck.path), m.name, tensor_specs(m.name, m.num_classes),
                        {n: (ck.file.by_name[n].dtype, ck.file.by_name[n].shape)
                         for n in ck.model_names})
