"""Strategy state that survives between rounds, in ``ingest --state-dir DIR``.

``vehicle-<id>.safetensors`` holds a vehicle's FedDyn g_k or SCAFFOLD c_k;
``edge-<id>.safetensors`` holds the edge's own server state (FedAvgM v, FedDyn h).
Each file records the model and strategy it belongs to and the base it was last advanced
from; another model's state, or advancing twice from one base, is refused.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import torch

from .errors import FedrcError
from .safetensors_io import SafetensorsFile, write_file

_SAFE = re.compile(r"[^A-Za-z0-9._-]")
META = "fedrc-state"


def _path(root: Path, kind: str, ident: str) -> Path:
    return root / f"{kind}-{_SAFE.sub('_', ident)}.safetensors"


def load_state(root: Path, kind: str, ident: str, model: str, strategy: str,
               base_sha: str, shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    """A vehicle's or edge's state; empty when it is seen for the first time."""
    p = _path(root, kind, ident)
    if not p.is_file():
        return {}
    with SafetensorsFile(p) as f:
        try:
            info: dict[str, Any] = json.loads(f.metadata.get(META, "{}"))
        except json.JSONDecodeError as exc:
            raise FedrcError(f"{p}: state file has a damaged header") from exc
        if info.get("model") != model or info.get("strategy") != strategy:
            raise FedrcError(f"{p}: state of model {info.get('model')!r} / strategy "
                             f"{info.get('strategy')!r}, not {model!r} / {strategy!r}")
        if info.get("base_sha256") == base_sha:
            raise FedrcError(f"{p}: state was already advanced from this base; a round must "
                             "not be ingested twice into one state folder")
        tensors = dict(f.iter_tensors())
    for name, t in tensors.items():
        key = name.split(".", 1)[1] if "." in name else name
        if key not in shapes or tuple(t.shape) != shapes[key]:
            raise FedrcError(f"{p}: tensor {name!r} does not fit model {model!r}")
    return tensors


def save_state(root: Path, kind: str, ident: str, model: str, strategy: str, base_sha: str,
               round_: int, tensors: dict[str, torch.Tensor]) -> None:
    root.mkdir(parents=True, exist_ok=True)
    meta = {"model": model, "strategy": strategy, "base_sha256": base_sha, "round": round_,
            "kind": kind, "id": ident}
    write_file(_path(root, kind, ident), tensors, {META: json.dumps(meta)}, force=True)
