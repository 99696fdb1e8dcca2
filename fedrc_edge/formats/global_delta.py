"""A global checkpoint sent down as a delta from the round before (formats/codecs.md §5).

The cloud publishes round r's global G_r whole, and beside it a delta file: G_r's
safetensors header verbatim, each float32 parameter (and parameter state) tensor encoded by
the federation's codec against G_{r-1}, every other tensor whole (the signature included).
An edge that holds G_{r-1} rebuilds G_r byte for byte: the header, then every tensor in
G_r's order, each encoded one as ``G_{r-1} + decode`` in float32, exactly as the cloud made
G_r (``compressed.rebuilt``). The result must have the sha256 and size the delta promises;
it is then opened, verified and signed-checked as any global is, so the delta file itself
needs no signature: nothing an edge acts on comes from it unchecked.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

from ..codecs import SIDE_PREFIX, Codec, CodecError
from ..codecs.base import sides_by_owner
from ..errors import FedrcError
from ..files import bounded_json, storage
from .checkpoint import STATE_PREFIX
from .compressed import codec_of, encodes, rebuilt
from .header import CodecRecord
from .safetensors_io import (
    MAX_HEADER_BYTES,
    SafetensorsFile,
    TensorInfo,
    parse_header_json,
    tensor_bytes,
    torch_dtype,
    write_file,
)

DELTA_KEY = "fedrc-delta"
HEADER_TENSOR = f"{SIDE_PREFIX}header"  # the global's first 8 + N bytes, verbatim
FORMAT = "fedrc-global-delta"


@dataclass(frozen=True)
class DeltaRecord:
    """What a delta file says of itself: the global it rebuilds (round, sha256, bytes),
    the global it is taken against, and the codec."""

    round: int
    base_sha256: str
    global_sha256: str
    global_bytes: int
    codec: CodecRecord

    def to_json(self) -> dict[str, object]:
        return {"format": FORMAT, "version": 1, "round": self.round,
                "base": {"sha256": self.base_sha256},
                "global": {"sha256": self.global_sha256, "bytes": self.global_bytes},
                "codec": self.codec.to_json()}

    @classmethod
    def from_json(cls, text: str, where: str) -> DeltaRecord:
        try:
            doc = bounded_json.loads(text)
            if doc.get("format") != FORMAT or doc.get("version") != 1:
                raise ValueError(f"not a {FORMAT} version 1")
            rec = cls(int(doc["round"]), str(doc["base"]["sha256"]),
                      str(doc["global"]["sha256"]), int(doc["global"]["bytes"]),
                      CodecRecord.from_json(doc["codec"]))
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise FedrcError(f"{where}: {DELTA_KEY}: {exc}") from None
        if rec.global_bytes < 8 or rec.round < 1:
            raise FedrcError(f"{where}: {DELTA_KEY}: round or size out of range")
        return rec


def encode_global(c: Codec, values: Mapping[str, torch.Tensor],
                  prev: Mapping[str, torch.Tensor], carry: Mapping[str, torch.Tensor]
                  ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor],
                             dict[str, torch.Tensor]]:
    """A global's values as the edges will rebuild them, the stored tensors of its delta
    (the encoded ones only) and the cloud's next carry: each encoded tensor is
    ``prev + decode(encode(value - prev + carry))``, every other tensor as it is."""
    from .compressed import encode_update

    stored, new_carry = encode_update(c, values, prev, carry)
    out: dict[str, torch.Tensor] = {}
    encoded: dict[str, torch.Tensor] = {}
    sides = sides_by_owner(stored)
    for name, value in values.items():
        if name in stored and stored[name] is value:
            out[name] = value
            continue
        mine = {k: stored[k] for k in (name, *sides.get(name, ()))}
        encoded.update(mine)
        start = prev.get(name)
        out[name] = rebuilt(start if start is not None else torch.zeros_like(value),
                            c.decode(name, mine, tuple(value.shape)))
    return out, encoded, new_carry


def write_delta(path: str | Path, global_path: str | Path, encoded: Mapping[str, torch.Tensor],
                record: DeltaRecord, force: bool) -> tuple[str, int]:
    """The delta file of the global at ``global_path`` (written, read back for its header
    bytes and its whole tensors): ``encoded`` for the encoded tensors. Returns the delta's
    sha256 and size."""
    tensors: dict[str, torch.Tensor] = dict(encoded)
    with SafetensorsFile(global_path) as g:
        head = bytes(g.source.pread(g.data_offset, 0))
        for t in g.tensors:
            if t.name not in encoded:
                tensors[t.name] = g.read(t.name)
    tensors[HEADER_TENSOR] = torch.frombuffer(bytearray(head), dtype=torch.uint8)
    sha, writer = write_file(path, tensors, {DELTA_KEY: json.dumps(record.to_json())},
                             force=force)
    assert sha is not None
    return sha, writer.size


def read_record(path: str | Path) -> DeltaRecord:
    """A delta file's record, from its header alone."""
    with SafetensorsFile(path) as d:
        return _record(d)


def _record(d: SafetensorsFile) -> DeltaRecord:
    text = d.metadata.get(DELTA_KEY)
    if text is None:
        raise FedrcError(f"{d.path}: not a global delta (no {DELTA_KEY!r} metadata)")
    return DeltaRecord.from_json(text, str(d.path))


def rebuild_global(delta: str | Path, base: str | Path, out: str | Path,
                   force: bool = False) -> DeltaRecord:
    """Round r's global from round r-1's (``base``) and the delta, byte for byte; refused
    (and nothing left at ``out``) unless it has the sha256 and size the delta promises."""
    with SafetensorsFile(delta) as d, SafetensorsFile(base) as b:
        rec = _record(d)
        c = codec_of(rec.codec, str(d.path))
        head_info = d.by_name.get(HEADER_TENSOR)
        if head_info is None or head_info.dtype != "U8" or not 8 <= head_info.nbytes <= \
                min(rec.global_bytes, MAX_HEADER_BYTES):
            raise FedrcError(f"{d.path}: {HEADER_TENSOR}: missing or out of bounds")
        head = bytes(d.read_bytes(head_info))
        (hlen,) = struct.unpack("<Q", head[:8])
        if hlen != len(head) - 8:
            raise FedrcError(f"{d.path}: {HEADER_TENSOR}: length field {hlen} is not the "
                             f"header's {len(head) - 8} bytes")
        _, order = parse_header_json(f"{d.path}: {HEADER_TENSOR}", head[8:],
                                     rec.global_bytes - len(head))
        output = storage.output(storage.location(out), force=force)
        try:
            output.write(head)
            sides = sides_by_owner(d.by_name)
            for info in order:
                output.write(tensor_bytes(_tensor(d, b, c, info, sides)))
            sha = output.seal(digest=True)
            if sha != rec.global_sha256 or output.size() != rec.global_bytes:
                raise FedrcError(f"{d.path}: rebuilt from {base}, the global has sha256 "
                                 f"{sha} ({output.size()} bytes) where the delta promises "
                                 f"{rec.global_sha256} ({rec.global_bytes}): is {base} "
                                 f"round {rec.round - 1}'s global, sha256 {rec.base_sha256}?")
            output.publish()
        except BaseException:
            output.abort()
            raise
    return rec


def _tensor(d: SafetensorsFile, b: SafetensorsFile, c: Codec, info: TensorInfo,
            sides: Mapping[str, list[str]]) -> torch.Tensor:
    """One tensor of the global: decoded against the base when the delta encodes it, else
    the delta's whole copy, checked against the global's header."""
    prev = b.by_name.get(info.name)
    zero = prev is None and info.name.startswith(STATE_PREFIX)
    if c.name != "none" and (zero or prev is not None and (prev.dtype, prev.shape) == (
            info.dtype, info.shape)) and encodes(info.name, info.dtype):
        stored = {n: d.read(n) for n in (info.name, *sides.get(info.name, ()))
                  if n in d.by_name}
        try:
            delta = c.decode(info.name, stored, info.shape)
        except CodecError as exc:
            raise exc.naming(str(d.path)) from None
        start = torch.zeros(info.shape) if zero else b.read(info.name)
        return rebuilt(start, delta)
    whole = d.by_name.get(info.name)
    if whole is None or (whole.dtype, whole.shape) != (info.dtype, info.shape):
        raise FedrcError(f"{d.path}: tensor {info.name!r} is not the global's "
                         f"{info.dtype} {list(info.shape)}")
    t = d.read(info.name)
    assert t.dtype == torch_dtype(info.dtype)
    return t
