"""`.fedrc` checkpoint files: safetensors with a validated JSON header (formats/checkpoint.md).

Model tensors are stored under their state-dict names; strategy state under the reserved
prefix ``__fedrc__.``. The safetensors metadata has one key, ``fedrc``, holding the header.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jsonschema

from . import bounded_json, storage
from .errors import FedrcError
from .safetensors_io import SafetensorsFile, StreamWriter, write_file

if TYPE_CHECKING:
    import torch

from .signing import (
    SIGNATURE_BYTES,
    SIGNATURE_TENSOR,
    SignatureCheck,
    SigningKey,
    check_signature,
)

FORMAT = "fedrc-checkpoint"
VERSION = 1
STATE_PREFIX = "__fedrc__."
META_KEY = "fedrc"


@lru_cache(maxsize=1)
def schema() -> dict[str, Any]:
    text = resources.files("fedrc_edge").joinpath("schemas/checkpoint.schema.json").read_text()
    loaded: dict[str, Any] = json.loads(text)
    return loaded


def parse_header(text: str, where: str) -> dict[str, Any]:
    """The fedrc header from its JSON text: bounded parsing, then the schema, before any
    field is used."""
    try:
        header = bounded_json.loads(text)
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

    path: storage.Location
    header: dict[str, Any]
    file: SafetensorsFile

    @property
    def model_names(self) -> list[str]:
        return [t.name for t in self.file.tensors if not t.name.startswith(STATE_PREFIX)]

    @property
    def state_names(self) -> list[str]:
        return [t.name for t in self.file.tensors
                if t.name.startswith(STATE_PREFIX) and t.name != SIGNATURE_TENSOR]

    def signature(self) -> bytes | None:
        """The signature bytes when the signature tensor is where the format puts it: last
        in the data area, U8 [64], ending at the end of the file; else None."""
        info = self.file.by_name.get(SIGNATURE_TENSOR)
        if (info is None or info.dtype != "U8" or info.shape != (SIGNATURE_BYTES,)
                or self.file.data_offset + info.end != self.file.size):
            return None
        return bytes(self.file.read_bytes(info))

    def hash_and_verify(self) -> tuple[str, SignatureCheck]:
        """The file's sha256 and its signature check, from one read of the file."""
        sig = self.signature()
        signed_end = self.file.size - (SIGNATURE_BYTES if sig is not None else 0)
        h = hashlib.sha256()
        for piece in self.file.source.chunks(signed_end):
            h.update(piece)
        check = check_signature(self.header, sig, h.digest())
        if sig is not None:
            h.update(sig)
        return h.hexdigest(), check

    def read(self, name: str) -> torch.Tensor:
        return self.file.read(name)

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> Checkpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_checkpoint(path: str | Path) -> Checkpoint:
    """Open a checkpoint (a local path or a URL) and validate its header."""
    p = storage.location(path)
    if not storage.is_file(p):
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
    """A checkpoint's fedrc header (validated against the schema), without its tensors."""
    with open_checkpoint(path) as ck:
        return ck.header


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The model's plain torch state dict from a .fedrc file (strategy state left out).

    ``model.load_state_dict(fedrc_edge.load_state_dict("G.fedrc"))`` is all a user needs.
    """
    with open_checkpoint(path) as ck:
        return {name: ck.read(name) for name in ck.model_names}


def check_model_fit(ck: Checkpoint) -> None:
    """The header names a known model with its label space's class count, and the file's
    model tensors are exactly that model's (names, shapes, kinds of dtype)."""
    from .models import check_model_header, tensor_specs
    from .screening import check_model_tensors

    m = ck.header["model"]
    check_model_header(str(ck.path), m)
    check_model_tensors(str(ck.path), m["name"], tensor_specs(m["name"], m["num_classes"]),
                        {n: (ck.file.by_name[n].dtype, ck.file.by_name[n].shape)
                         for n in ck.model_names})


def load_model_tensors(path: str | Path, finite: bool = True
                       ) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Header and every tensor of a checkpoint whose model tensors fit its model, refusing
    non-finite model tensors (a diverged or forged model) unless ``finite`` is False."""
    with open_checkpoint(path) as ck:
        check_model_fit(ck)
        tensors = {t.name: ck.read(t.name) for t in ck.file.tensors}
    if finite:
        import torch

        for name in ck.model_names:
            t = tensors[name]
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise FedrcError(f"{path}: tensor {name!r} has non-finite values")
    return ck.header, tensors


def load_all(path: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    with open_checkpoint(path) as ck:
        return ck.header, {t.name: ck.read(t.name) for t in ck.file.tensors}


@dataclass
class StagedCheckpoint:
    """A checkpoint written and fsynced but not yet in place (see ``stage_checkpoint``)."""

    path: storage.Location
    sha256: str
    writer: StreamWriter

    def publish(self) -> None:
        self.writer.publish()

    def abort(self) -> None:
        self.writer.abort()


def stage_checkpoint(
    path: str | Path, header: dict[str, Any], tensors: dict[str, torch.Tensor], force: bool,
    sign_key: SigningKey | None = None,
) -> StagedCheckpoint:
    """Validate and write to a temp file beside ``path``, signed with ``sign_key`` if given
    (the header then records the signer); the sha256 is known before it is published, so
    state that names it can be committed first."""
    if sign_key is not None:
        header["signer"] = sign_key.signer_record()
    validate_header(header, str(path))
    sha, writer = write_file(path, tensors, {META_KEY: dumps_header(header)}, force=force,
                             signer=sign_key, publish=False)
    assert sha is not None
    return StagedCheckpoint(storage.location(path), sha, writer)


def write_checkpoint(
    path: str | Path, header: dict[str, Any], tensors: dict[str, torch.Tensor], force: bool,
    sign_key: SigningKey | None = None,
) -> str:
    """Validate and write atomically (see ``stage_checkpoint``); returns the sha256."""
    staged = stage_checkpoint(path, header, tensors, force, sign_key)
    try:
        staged.publish()
    except BaseException:
        staged.abort()
        raise
    return staged.sha256
