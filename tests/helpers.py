"""Shared builders for tests: small checkpoints and logs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from fedrc_edge.formats.checkpoint import FORMAT, VERSION, write_checkpoint
from fedrc_edge.formats.provenance import provenance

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
                      "distance": 0.0, "weight": 1.0, "proportion": 1.0, "frames": n,
                      "steps": 1000}],  # room for the counters of model_tensors
        "base": {"sha256": base_sha, "round": round_ - 1},
        "provenance": provenance({}, [], seed=0).to_json(),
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


def trained_global(folder: Path, logs: Path, size: str, steps: int) -> Path:
    """g1.fedrc in ``folder``: the tiny camvid11 model after one ingest of ``logs/city-a``
    (``steps`` local steps) merged alone: a model that has seen real training."""
    from fedrc_edge.cli import main

    g0, e, g1 = folder / "g0.fedrc", folder / "e.fedrc", folder / "g1.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", size, "--out", str(g0)]) == 0
    assert main(["ingest", str(logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--local-steps", str(steps), "--out", str(e)]) == 0
    assert main(["merge", str(e), "--out", str(g1)]) == 0
    return g1


def two_edges(folder: Path, logs: Path, *train: str) -> dict[str, Path]:
    """g0.fedrc (the tiny camvid11 model at 32x32) and edges ``a`` and ``b`` trained from
    it on ``logs/city-a`` and ``city-b`` with the ingest options ``train``: paths by name,
    and the folder as ``dir``."""
    from fedrc_edge.cli import main

    g0 = folder / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    out = {"dir": folder, "g0": g0}
    for e, city in (("a", "city-a"), ("b", "city-b")):
        out[e] = folder / f"{e}.fedrc"
        assert main(["ingest", str(logs / city), "--base", str(g0), "--edge-id", e, *train,
                     "--out", str(out[e])]) == 0
    return out


def write_edge(path: Path, tensors: dict[str, torch.Tensor], **kw: Any) -> Path:
    write_checkpoint(path, header(**kw), tensors, force=True)
    return path


def many_vehicles_edge(path: Path, vehicles: int, files: bool = False) -> Path:
    """An edge that honestly lists ``vehicles`` vehicles of one frame each (ids, Gaussians
    and, with ``files``, one log per vehicle), its stats their pooling by Eq. 8 (n_k = 1:
    n = N, mu = mean of the means, delta^2 = sum of the variances / N^2), written with
    safetensors itself: the header of a large fleet's edge."""
    import json
    import math

    import safetensors.torch

    means = [100.0 + (i % 7) for i in range(vehicles)]
    kids = [{"id": f"veh-{i:07d}", "kind": "vehicle", "n": 1, "mean": m, "var": 50.0,
             "distance": 0.0, "weight": 1.0 / vehicles, "proportion": 1.0 / vehicles,
             "frames": 1,
             **({"files": [{"path": f"s3://fleet/veh-{i:07d}/drive.mcap",
                            "sha256": f"{i:064x}", "bytes": 4096, "frames": 1,
                            "skipped": 0}]} if files else {})}
            for i, m in enumerate(means)]
    h = header(n=vehicles, mean=math.fsum(means) / vehicles, var=50.0 * vehicles / vehicles**2)
    h["children"] = kids
    safetensors.torch.save_file(model_tensors(1.0), str(path),
                                metadata={"fedrc": json.dumps(h)})
    return path
