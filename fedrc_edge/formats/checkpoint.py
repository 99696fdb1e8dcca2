"""`.fedrc` checkpoint files: safetensors with a validated JSON header (formats/checkpoint.md).

Model tensors are stored under their state-dict names; strategy state under the reserved
prefix ``__fedrc__.``. The safetensors metadata has one key, ``fedrc``, holding the header.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import FedrcError
from ..files import bounded_json, storage
from .header import Header
from .safetensors_io import MAX_HEADER_BYTES, SafetensorsFile, StreamWriter, write_file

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


@dataclass(frozen=True)
class HeaderLimits:
    """Work bounds on one checkpoint header, checked before the schema (formats/checkpoint.md
    §3a). The defaults admit an edge that honestly lists a million vehicles (a header of
    several hundred MB is refused by ``max_header_bytes`` first); every check after them is
    linear in the header's size."""

    max_header_bytes: int = MAX_HEADER_BYTES
    max_children: int = 1_000_000
    max_files_per_child: int = 100_000

    def __post_init__(self) -> None:
        for name in ("max_header_bytes", "max_children", "max_files_per_child"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"HeaderLimits.{name} must be a positive integer, "
                                 f"got {value!r}")


DEFAULT_HEADER_LIMITS = HeaderLimits()


@lru_cache(maxsize=1)
def schema() -> dict[str, Any]:
    text = resources.files("fedrc_edge").joinpath("schemas/checkpoint.schema.json").read_text()
    loaded: dict[str, Any] = json.loads(text)
    return loaded


@lru_cache(maxsize=1)
def _compiled_schema() -> Callable[[Any], Any]:
    """The schema compiled to Python by fastjsonschema: about 20 µs a child where
    jsonschema's interpreter took 200-400 µs (a 250,000-vehicle edge took minutes)."""
    import fastjsonschema

    # a copy: compiling rewrites the $refs of the dict it is given
    validate: Callable[[Any], Any] = fastjsonschema.compile(copy.deepcopy(schema()))
    return validate


def parse_header(text: str, where: str,
                 limits: HeaderLimits = DEFAULT_HEADER_LIMITS) -> Header:
    """The fedrc header from its JSON text: bounded parsing, the work bounds, then the
    schema, before any field is used; then the typed records, once."""
    if len(text) > limits.max_header_bytes:  # the file's header bounds it already
        raise FedrcError(f"{where}: header of {len(text)} characters is over the limit of "
                         f"{limits.max_header_bytes}")
    try:
        header = bounded_json.loads(text)
    except ValueError as exc:
        raise FedrcError(f"{where}: checkpoint header is not valid JSON ({exc})") from exc
    check_header_limits(header, where, limits)
    validate_header(header, where)
    return Header.from_json(header)


def check_header_limits(header: Any, where: str, limits: HeaderLimits) -> None:
    """Counts bounded before the schema walks them: children, and files per child."""
    if not isinstance(header, dict):
        return  # the schema says what is wrong
    children = header.get("children")
    if not isinstance(children, list):
        return
    if len(children) > limits.max_children:
        raise FedrcError(f"{where}: header lists {len(children)} children, over the limit of "
                         f"{limits.max_children}")
    for i, child in enumerate(children):
        files = child.get("files") if isinstance(child, dict) else None
        if isinstance(files, list) and len(files) > limits.max_files_per_child:
            raise FedrcError(f"{where}: children[{i}].files lists {len(files)} files, over "
                             f"the limit of {limits.max_files_per_child}")


def validate_header(header: Any, where: str) -> None:
    """The header against formats/checkpoint.schema.json, then finiteness of every child's
    numbers (the schema's number type admits no NaN from our parser, but a caller may
    build a header in memory)."""
    import fastjsonschema

    try:
        _compiled_schema()(header)
    except fastjsonschema.JsonSchemaValueException as err:
        loc = "/".join(str(p) for p in (err.path or [])[1:]) or "(top)"
        message = (err.message or "").removeprefix(err.name or "").strip()
        raise FedrcError(f"{where}: checkpoint header fails the schema at "
                         f"{loc}: {message}") from None
    for child in header["children"]:
        for key in ("mean", "var", "distance", "weight", "proportion"):
            if not math.isfinite(child[key]):
                raise FedrcError(f"{where}: child {child['id']!r} has non-finite {key}")


def dumps_header(header: Header) -> str:
    """The one way a header is written: its JSON object (``Header.to_json``), checked
    against the schema, with shortest round-trip float repr (Python's repr) and no
    NaN/Infinity."""
    obj = header.to_json()
    validate_header(obj, f"header of {header.kind} {header.id!r}")
    return json.dumps(obj, allow_nan=False, sort_keys=False, separators=(",", ":"))


def as_header(header: Header | Mapping[str, Any], where: str) -> Header:
    """A header given as records, or as a JSON object (a third party's, a test's): the
    object is schema-checked first, as a file's header is."""
    if isinstance(header, Header):
        return header
    validate_header(header, where)
    return Header.from_json(header)


@dataclass
class Checkpoint:
    """An opened .fedrc file: its header and a bounded, streaming tensor reader."""

    path: storage.Location
    header: Header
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
        check = check_signature(self.header.signer, sig, h.digest())
        if sig is None and SIGNATURE_TENSOR in self.file.by_name and not check.signed \
                and not check.reason:
            # a signature tensor the format does not place: never read as "unsigned"
            check = SignatureCheck(False, None, False, "the signature tensor is not the last "
                                   "tensor ending at the end of the file")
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


def open_checkpoint(path: str | Path, limits: HeaderLimits = DEFAULT_HEADER_LIMITS
                    ) -> Checkpoint:
    """Open a checkpoint (a local path or a URL) and validate its header within
    ``limits``."""
    p = storage.location(path)
    if not storage.is_file(p):
        raise FedrcError(f"{p}: no such file")
    f = SafetensorsFile(p, limits.max_header_bytes)
    try:
        text = f.metadata.get(META_KEY)
        if text is None:
            raise FedrcError(f"{p}: not a .fedrc checkpoint (no 'fedrc' metadata key)")
        header = parse_header(text, str(p), limits)
    except BaseException:
        f.close()
        raise
    return Checkpoint(p, header, f)


def read_header(path: str | Path) -> Header:
    """A checkpoint's fedrc header (validated against the schema), without its tensors;
    ``.to_json()`` gives the JSON object as written."""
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
    from ..models import check_model_header, check_model_tensors, tensor_specs

    m = ck.header.model
    check_model_header(str(ck.path), m)
    check_model_tensors(str(ck.path), m.name, tensor_specs(m.name, m.num_classes),
                        {n: (ck.file.by_name[n].dtype, ck.file.by_name[n].shape)
                         for n in ck.model_names})


def load_all(path: str | Path) -> tuple[Header, dict[str, torch.Tensor]]:
    """A checkpoint's header and every tensor (strategy state and signature included)."""
    with open_checkpoint(path) as ck:
        return ck.header, {t.name: ck.read(t.name) for t in ck.file.tensors}


@dataclass(frozen=True)
class Written:
    """A checkpoint a command wrote: where, its sha256, and its header as written (what
    ``init_global``, ``ingest`` and ``merge`` return)."""

    path: str
    sha256: str
    header: Header


@dataclass
class StagedCheckpoint:
    """A checkpoint written and fsynced but not yet in place (see ``stage_checkpoint``)."""

    path: storage.Location
    sha256: str
    header: Header  # as written (with its signer when signed)
    writer: StreamWriter

    @property
    def size(self) -> int:
        return self.writer.size

    def publish(self) -> None:
        self.writer.publish()

    def abort(self) -> None:
        self.writer.abort()


def stage_checkpoint(
    path: str | Path, header: Header | Mapping[str, Any], tensors: dict[str, torch.Tensor],
    force: bool, sign_key: SigningKey | None = None,
) -> StagedCheckpoint:
    """Validate and write to a temp file beside ``path``, signed with ``sign_key`` if given
    (the header then records the signer); the sha256 is known before it is published, so
    state that names it can be committed first."""
    head = as_header(header, str(path))
    if sign_key is not None:
        head = replace(head, signer=sign_key.signer_record())
    sha, writer = write_file(path, tensors, {META_KEY: dumps_header(head)}, force=force,
                             signer=sign_key, publish=False)
    assert sha is not None
    return StagedCheckpoint(storage.location(path), sha, head, writer)


def write_checkpoint(
    path: str | Path, header: Header | Mapping[str, Any], tensors: dict[str, torch.Tensor],
    force: bool, sign_key: SigningKey | None = None,
) -> Written:
    """Validate and write atomically (see ``stage_checkpoint``); returns what was written
    (its sha256, and its header as written)."""
    staged = stage_checkpoint(path, header, tensors, force, sign_key)
    try:
        staged.publish()
    except BaseException:
        staged.abort()
        raise
    return Written(str(path), staged.sha256, staged.header)
