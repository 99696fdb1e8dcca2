"""How well each SCAFFOLD control estimates the local gradient on the real model.

One CamVid vehicle (87 frames of 0016E5), the tiny DeepLabv3+ at 72x96 from its round-0
weights, one local epoch of Adam (lr 1e-3, batch 8) with c = c_k = 0. The reference is the
vehicle's full-batch gradient at w_start (every frame once, in training mode, as the
minibatches see it). Printed: RMS of each estimate over the RMS of the reference, and their
cosine.

    fedrc import camvid ../shared/datasets/camvid --out out/camvid-logs
    python experiments/scaffold_control.py out/camvid-logs/camvid-0016E5/0016E5-v1
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from fedrc_edge.edge.frames import VehicleFrames, to_tensors
from fedrc_edge.edge.training import TrainConfig, batches, task_loss, train_vehicle
from fedrc_edge.maths.labels import SPACES
from fedrc_edge.models import build_model
from fedrc_edge.strategies import ClientContext, make_strategy

SIZE = (72, 96)


def flat(ts: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.cat([t.flatten().double() for t in ts.values()])


def main() -> None:
    files = sorted(Path(sys.argv[1]).glob("*.mcap"))
    frames = VehicleFrames(files, SPACES["camvid11"], SIZE)
    torch.manual_seed(0)
    model = build_model("deeplabv3plus-tiny", 11)
    start = {k: v.detach().clone() for k, v in model.state_dict().items()}
    params = [k for k, _ in model.named_parameters()]
    cfg = TrainConfig(SIZE, lr=1e-3)

    model.train()
    model.zero_grad()
    count = 0
    for batch in batches(frames, cfg, np.random.default_rng(0)):
        x, y = to_tensors(batch)
        (task_loss(model(x), y, None) * len(batch)).backward()
        count += len(batch)
    ref = flat({k: p.grad / count for k, p in model.named_parameters()})  # type: ignore[operator]

    zero = {k: torch.zeros_like(start[k]) for k in params}
    for control in ("gradients", "option-ii"):
        model.load_state_dict(start)
        ctx = ClientContext({k: start[k] for k in params}, {"c": zero}, {"c": zero}, [1], [1],
                            None, cfg.lr)
        hooks = make_strategy("scaffold", params={"control": control}).client(ctx)
        res = train_vehicle(model, frames, cfg, hooks, 0, torch.device("cpu"))
        est = flat(res.client.state["c"])
        rms = float(est.norm() / ref.norm())
        cos = float(torch.dot(est, ref) / (est.norm() * ref.norm()))
        print(f"{control:<10} RMS / reference RMS = {rms:8.2f}   cosine = {cos:5.2f}   "
              f"({res.steps} Adam steps)")


if __name__ == "__main__":
    main()
