"""Shared builders for tests: small checkpoints and logs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from fedrc_edge.checkpoint import FORMAT, VERSION, write_checkpoint
from fedrc_edge.provenance import provenance

SHA0 = "0" * 64


def header(kind: str = "edge", ident: str = "e1", round_: int = 1, n: int = 10,
           mean: float = 100.0, var: float = 50.0, strategy: str = "fedrc",
           weighting: str = "fedrc", base_sha: str = SHA0, **extra: Any) -> dict[str, Any]:
    h: dict[str, Any] = {
        "format": FORMAT, "version": VERSION, "kind": kind, "id": ident, "round": round_,
        "model": {"name": "deeplabv3plus-tiny", "num_classes": 11, "label_space": "camvid11",
                  "input_size": [64, 96]},
        "strategy": {"name": strategy, "weighting": weighting},
        "stats": {"n": n, "mean": mean, "var": var},
        "children": [{"id": f"{ident}-v1", "kind": "vehicle", "n": n, "mean": mean, "var": var,
                      "distance": 0.0, "weight": 1.0, "proportion": 1.0, "frames": n}],
        "base": {"sha256": base_sha, "round": round_ - 1},
        "provenance": provenance({}, [], seed=0),
    }
    h.update(extra)
    return h


def model_tensors(scale: float, classes: int = 11) -> dict[str, torch.Tensor]:
    """The tiny model's state dict with every float value ``scale`` (running variances
    ``2 * scale``) and every counter ``int(10 * scale)``: edges whose averages are known."""
    from fedrc_edge.models import build_model

    out = {}
    for k, t in build_model("deeplabv3plus-tiny", classes).state_dict().items():
        if t.is_floating_point():
            out[k] = torch.full(t.shape, 2 * scale if k.endswith("running_var") else scale)
        else:
            out[k] = torch.full(t.shape, int(10 * scale), dtype=t.dtype)
    return out


def write_edge(path: Path, tensors: dict[str, torch.Tensor], **kw: Any) -> Path:
    write_checkpoint(path, header(**kw), tensors, force=True)
    return path
