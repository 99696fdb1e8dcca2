"""`.fedrc` checkpoint files: safetensors with a validated JSON header (formats/checkpoint.md).

Model tensors are stored under their state-dict names; strategy state under the reserved
prefix ``__fedrc__.``. The safetensors metadata has one key, ``fedrc``, holding the header.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import jsonschema
import torch

from .atomic import sha256_file
from .errors import FedrcError
from .safetensors_io import SafetensorsFile, write_file

FORMAT = "fedrc-checkpoint"
VERSION = 1
STATE_PREFIX = "__fedrc__."
META_KEY = "fedrc"


@lru_cache(maxsize=1)
def schema() -> dict[str, Any]:
    text = resources.files("fedrc_edge").joinpath("schemas/checkpoint.schema.json").read_text()
    loaded: dict[str, Any] = json.loads(text)
    return loaded


def _reject_nonfinite(value: str) -> float:
    raise ValueError(f"non-finite number {value} in header")


def parse_header(text: str, where: str) -> dict[str, Any]:
    try:
        header = json.loads(text, parse_constant=_reject_nonfinite)
    except ValueError as exc:
        raise FedrcError(f"{where}: checkpoint header is not valid JSON ({exc})") from exc
    validate_header(header, where)
    return header


def validate_header(header: Any, where: str) -> None:
    validator = jsonschema.Draft202012Validator(schema())
    errors = sorted(validator.iter_errors(header), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        loc = "/".join(str(p) for p in err.absolute_path) or "(top)"
        raise FedrcError(f"{where}: checkpoint header fails the schema at {loc}: {err.message}")
    for child in header["children"]:
        for key in ("mean", "var", "distance", "weight", "proportion"):
            if not math.isfinite(child[key]):
                raise FedrcError(f"{where}: child {child['id']!r} has non-finite {key}")


def dumps_header(header: dict[str, Any]) -> str:
    """JSON with shortest round-trip float repr (Python's repr) and no NaN/Infinity."""
    return json.dumps(header, allow_nan=False, sort_keys=False, separators=(",", ":"))


@dataclass
class Checkpoint:
    """An opened .fedrc file: its header and a bounded, streaming tensor reader."""

    path: Path
    header: dict[str, Any]
    file: SafetensorsFile

    @property
    def model_names(self) -> list[str]:
        return [t.name for t in self.file.tensors if not t.name.startswith(STATE_PREFIX)]

    @property
    def state_names(self) -> list[str]:
        return [t.name for t in self.file.tensors if t.name.startswith(STATE_PREFIX)]

    def read(self, name: str) -> torch.Tensor:
        return self.file.read(name)

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> Checkpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_checkpoint(path: str | Path) -> Checkpoint:
    p = Path(path)
    if not p.is_file():
        raise FedrcError(f"{p}: no such file")
    f = SafetensorsFile(p)
    try:
        text = f.metadata.get(META_KEY)
        if text is None:
            raise FedrcError(f"{p}: not a .fedrc checkpoint (no 'fedrc' metadata key)")
        header = parse_header(text, str(p))
    except BaseException:
        f.close()
        raise
    return Checkpoint(p, header, f)


def read_header(path: str | Path) -> dict[str, Any]:
    with open_checkpoint(path) as ck:
        return ck.header


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The model's plain torch state dict from a .fedrc file (strategy state left out).

    ``model.load_state_dict(fedrc_edge.load_state_dict("G.fedrc"))`` is all a user needs.
    """
    with open_checkpoint(path) as ck:
        return {name: ck.read(name) for name in ck.model_names}


def load_all(path: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    with open_checkpoint(path) as ck:
        return ck.header, {t.name: ck.read(t.name) for t in ck.file.tensors}


def write_checkpoint(
    path: str | Path, header: dict[str, Any], tensors: dict[str, torch.Tensor], force: bool
) -> str:
    """Validate and write atomically; returns the new file's sha256."""
    validate_header(header, str(path))
    write_file(path, tensors, {META_KEY: dumps_header(header)}, force=force)
    return sha256_file(path)
