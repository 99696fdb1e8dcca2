"""A checkpoint whose parameter tensors an update codec stores (formats/codecs.md §4): which
tensors a codec encodes, an update's stored tensors against its base with error feedback,
and a view that reads a compressed contribution as the float32 checkpoint it stands for.

The view is what lets the merge stream compressed edges exactly as it streams plain ones:
its tensors are the base's names, dtypes and shapes, and a piece of a tensor is the base's
piece plus the decoded delta's (each tensor decoded once, when its first piece is read).
Hashes and signatures stay over the bytes as stored: ``hash_and_verify`` and
``signature`` read the real file.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from ..codecs import SIDE_PREFIX, Codec, CodecError, codec
from ..codecs.base import Decoder, RowsDecoder, numel_of, side_owner
from ..errors import FedrcError, UsageError
from ..strategies.base import is_parameter
from .checkpoint import STATE_PREFIX, Checkpoint
from .header import CodecRecord, Header
from .safetensors_io import (
    SafetensorsFile,
    TensorInfo,
    bytes_to_flat,
    dtype_name,
    tensor_bytes,
    torch_dtype,
)
from .signing import SIGNATURE_TENSOR, SignatureCheck

if TYPE_CHECKING:
    from ..strategies.workspace import Workspace


def encodes(name: str, dtype: str) -> bool:
    """Whether a tensor is stored by the codec (§1): a float32 parameter, not a BatchNorm
    buffer, an integer or the signature, or a parameter's float32 state tensor."""
    if dtype != "F32" or name == SIGNATURE_TENSOR:
        return False
    return is_parameter(param_of(name), True)


def param_of(name: str) -> str:
    """The parameter a tensor belongs to: a state tensor ``__fedrc__.KEY.PARAM``'s PARAM,
    else the tensor itself."""
    if name.startswith(STATE_PREFIX):
        return name[len(STATE_PREFIX):].split(".", 1)[-1]
    return name


def codec_of(record: CodecRecord | None, where: str) -> Codec:
    """The codec a header names (``none`` when it names none), its parameters checked: an
    unknown codec or parameter in a file is bad input (exit 3), not wrong use."""
    if record is None:
        return codec("none")
    try:
        return codec(record.name, dict(record.params))
    except UsageError as exc:
        raise FedrcError(f"{where}: codec: {exc}") from exc


def encode_update(c: Codec, values: Mapping[str, torch.Tensor],
                  base: Mapping[str, torch.Tensor], carry: Mapping[str, torch.Tensor]
                  ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The stored tensors of ``values`` against ``base`` (each encoded tensor's delta from
    the base's same-named tensor, or from zero for a state tensor the base lacks, plus its
    carry; the rest whole), in ``values``' order, and the next carry (what the encoding
    dropped, by tensor name; empty for a lossless codec)."""
    stored: dict[str, torch.Tensor] = {}
    new_carry: dict[str, torch.Tensor] = {}
    for name, value in values.items():
        b = base.get(name)
        if b is None and name.startswith(STATE_PREFIX):
            b = torch.zeros_like(value)
        if c.name == "none" or b is None or b.shape != value.shape \
                or not encodes(name, dtype_name(value.dtype)):
            stored[name] = value
            continue
        before = carry.get(name)
        enc, left = c.compress(name, (value.float() - b.float()).flatten(),
                               None if before is None else before.float().flatten())
        stored.update(enc.tensors)
        if left is not None:
            new_carry[name] = left.reshape(value.shape)
    return stored, new_carry


def rebuilt(base: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """A tensor's value from its base and decoded delta: the one float32 sum that every
    party computes (the cloud's published global and the edges' rebuild agree bit for bit)."""
    return (base.float().flatten() + delta.float().flatten()).reshape(base.shape)


class _FileForm:
    """The real file's stored tensors as a codec's decoder reads them (``StoredForm``):
    their header entries, and ranges read into one buffer a stored tensor, reused (a read
    is valid until the next of the same tensor; a fresh buffer a piece cost its zeroing
    and page faults)."""

    def __init__(self, real: SafetensorsFile, keep: int = 4) -> None:
        self.real, self.keep = real, keep  # buffers kept: the stored tensors last read
        self._buffers: dict[str, bytearray] = {}

    def meta(self, key: str) -> tuple[torch.dtype, tuple[int, ...]] | None:
        info = self.real.by_name.get(key)
        return None if info is None else (torch_dtype(info.dtype), info.shape)

    def read(self, key: str, lo: int, hi: int, into: torch.Tensor | None = None
             ) -> torch.Tensor:
        info = self.real.by_name[key]
        item = info.nbytes // max(numel_of(info.shape), 1) if info.nbytes else 1
        size = (hi - lo) * item
        if into is not None:
            assert into.is_contiguous() and into.numel() * into.element_size() == size
            if size:
                self.real.read_into(info, lo * item, into.view(torch.uint8).numpy().data)
            return into
        buf = self._buffers.pop(key, None)
        if buf is None and len(self._buffers) >= self.keep:  # the oldest one's, reused
            buf = self._buffers.pop(next(iter(self._buffers)))
        if buf is None or len(buf) < size:
            buf = bytearray(size)
        self._buffers[key] = buf
        view = self.real.read_into(info, lo * item, memoryview(buf)[:size])
        return bytes_to_flat(view, info.dtype)


@dataclass(frozen=True)
class _Slot:
    """One tensor of the view: as the base lays it out, where its bytes come from."""

    info: TensorInfo  # its virtual place (base dtype and shape)
    real: TensorInfo  # the payload (or whole tensor) in the real file
    encoded: bool


class DecodedFile:
    """A compressed contribution read as the float32 file it stands for: the tensors of
    the real file, each encoded one as the base's F32 tensor of the same name (§4), the
    side tensors hidden. Read-only; checked against the codec and the base on opening
    (every stored tensor accounted for), each tensor decoded when first read."""

    def __init__(self, real: SafetensorsFile, c: Codec, base: SafetensorsFile,
                 where: str, ring: int = 3) -> None:
        self.real, self.codec, self.base, self.where = real, c, base, where
        self.path, self.size = real.path, real.size
        self.header_bytes, self.metadata = real.header_bytes, real.metadata
        self.source, self.data_offset = real.source, real.data_offset
        self._slots = self._layout()
        self.tensors = [s.info for s in self._slots]
        self.by_name = {s.info.name: s.info for s in self._slots}
        self._slot = {s.info.name: s for s in self._slots}
        self.stored_form = _FileForm(real)
        self._decoders: dict[str, Decoder] = {}
        # decoders kept: a parameter's and each of its encoded states', read in turn
        self._keep = 1 + len({s.info.name[len(STATE_PREFIX):].split(".", 1)[0]
                              for s in self._slots
                              if s.encoded and s.info.name.startswith(STATE_PREFIX)})
        # the merge's pieces, reused in turn: a piece is aggregated before its buffer's
        # next turn (``ring``: the merge's reader runs at most ``ring - 3`` pieces ahead)
        self._ring = [torch.empty(0) for _ in range(ring)]
        self._turn = 0

    def _layout(self) -> list[_Slot]:
        slots, pos = [], 0
        used: set[str] = set()
        for t in self.real.tensors:
            if t.name.startswith(SIDE_PREFIX):
                continue
            shape = self._base_shape(t.name)
            if shape is not None:
                info = TensorInfo(t.name, "F32", shape, pos, pos + 4 * numel_of(shape))
                used.add(t.name)
            else:
                info = TensorInfo(t.name, t.dtype, t.shape, pos, pos + t.nbytes)
            slots.append(_Slot(info, t, shape is not None))
            pos = info.end
        stray = sorted(t.name for t in self.real.tensors if t.name.startswith(SIDE_PREFIX)
                       and side_owner(t.name) not in used)
        if stray:
            raise CodecError("layout", stray[0], "is a side tensor of no encoded tensor of "
                             "the base", self.where)
        return slots

    def _base_shape(self, name: str) -> tuple[int, ...] | None:
        """The shape of an encoded tensor (its base's, or for a state tensor the base
        lacks, its parameter's), None for a tensor stored whole."""
        b = self.base.by_name.get(name)
        if b is None and name.startswith(STATE_PREFIX):
            b = self.base.by_name.get(param_of(name))
        if b is None or not encodes(name, b.dtype):
            return None
        return b.shape

    def _decoder(self, name: str) -> Decoder:
        """Tensor ``name``'s decoder, its stored layout checked against the codec's spec;
        kept while the tensor's pieces are read (the merge reads a tensor's pieces in order,
        every edge's at each piece), then dropped."""
        hit = self._decoders.get(name)
        if hit is not None:
            return hit
        slot = self._slot[name]
        try:
            dec = self.codec.decoder(name, self.stored_form, slot.info.shape)
        except CodecError as exc:
            raise exc.naming(self.where) from None
        if len(self._decoders) >= self._keep:  # a parameter and its state tensors, in turn
            self._decoders.pop(next(iter(self._decoders)))
        self._decoders[name] = named = _Named(dec, self.where)
        return named

    def value_into(self, name: str, lo: int, hi: int, start: torch.Tensor | None,
                   out: torch.Tensor) -> torch.Tensor:
        """Elements [lo, hi) of an encoded tensor's value into ``out``: ``start`` (the
        base's) plus the delta's, or the delta's alone (a state tensor the base lacks)."""
        dec = self._decoder(name)
        if start is None:
            return dec.delta_into(lo, hi, out)
        return dec.value_into(lo, hi, start.float(), out)

    def decoder_of(self, name: str) -> Decoder:
        """Encoded tensor ``name``'s decoder (formats/codecs.md), as ``piece`` uses it."""
        return self._decoder(name)

    def encoded(self, name: str) -> bool:
        """Whether tensor ``name`` is stored by the codec (else whole)."""
        return self._slot[name].encoded

    def piece(self, name: str, lo: int, hi: int, start: torch.Tensor | None) -> torch.Tensor:
        """Elements [lo, hi) of an encoded tensor's value, given the base's same elements
        (``start``; None for a state tensor the base lacks, whose base is zero): the merge's
        path, which reads the base once for every edge. Decoded into buffers reused in turn
        (valid for ``ring - 1`` more pieces)."""
        self._turn = (self._turn + 1) % len(self._ring)
        if self._ring[self._turn].numel() < hi - lo:
            self._ring[self._turn] = torch.empty(hi - lo)
        return self.value_into(name, lo, hi, start, self._ring[self._turn][:hi - lo])

    def read_into(self, info: TensorInfo, start: int, view: memoryview) -> memoryview:
        """Bytes [start, start + len(view)) of a tensor: an encoded one's from the elements
        they cover alone (the base's and the delta's), as ``piece`` gives them."""
        slot = self._slot[info.name]
        if not slot.encoded:
            return self.real.read_into(slot.real, start, view)
        stop = start + len(view)
        if not 0 <= start <= stop <= info.nbytes:
            raise FedrcError(f"{self.where}: byte range outside tensor {info.name!r}")
        lo, hi = start // 4, -(-stop // 4)  # the float32 elements the range touches
        b = self.base.by_name.get(info.name)
        base = None if b is None else bytes_to_flat(self.base.read_bytes(b, 4 * lo, 4 * hi),
                                                    "F32")
        value = self.value_into(info.name, lo, hi, base, torch.empty(hi - lo))
        view[:] = tensor_bytes(value)[start - 4 * lo:stop - 4 * lo]
        return view

    def read_bytes(self, info: TensorInfo, start: int = 0, end: int | None = None
                   ) -> bytearray:
        stop = info.nbytes if end is None else end
        data = bytearray(stop - start)
        self.read_into(info, start, memoryview(data))
        return data

    def read(self, name: str) -> torch.Tensor:
        info = self.by_name.get(name)
        if info is None:
            raise FedrcError(f"{self.where}: no tensor {name!r}")
        flat = bytes_to_flat(self.read_bytes(info), info.dtype)
        return flat.reshape(info.shape)

    def iter_tensors(self) -> Iterator[tuple[str, torch.Tensor]]:
        for info in self.tensors:
            yield info.name, self.read(info.name)

    def close(self) -> None:
        self.real.close()


def rows_decoder(views: Sequence[DecodedFile], name: str, workspace: Workspace
                 ) -> RowsDecoder:
    """Encoded tensor ``name`` in several contributions of one codec decoded together (row
    ``i`` contribution ``i``'s value, bit for bit as its ``piece`` gives it): the codec's
    path for all rows at once where it has one and every check passes, else row by row,
    where a check that fails names its file."""
    first = views[0]
    rows = None
    if all(v.codec == first.codec for v in views):
        rows = first.codec.rows_decoder(name, [v.stored_form for v in views],
                                        first.by_name[name].shape, workspace)
    return rows if rows is not None else _EachRow(views, name)


class _EachRow(RowsDecoder):
    """Row by row, each contribution's own decoder (made, and checked, here)."""

    def __init__(self, views: Sequence[DecodedFile], name: str) -> None:
        self.views, self.name = views, name
        for v in views:
            v.decoder_of(name)

    def values_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                    ) -> torch.Tensor:
        for v, row in zip(self.views, out, strict=True):
            v.value_into(self.name, lo, hi, start, row)
        return out

    def row(self, i: int) -> Decoder:
        return self.views[i].decoder_of(self.name)


@dataclass(frozen=True)
class _Named(Decoder):
    """A contribution's decoder whose refusals name its file (the one place a piece's
    refusal gets its file's name)."""

    inner: Decoder
    where: str

    def delta_into(self, lo: int, hi: int, out: torch.Tensor) -> torch.Tensor:
        try:
            return self.inner.delta_into(lo, hi, out)
        except CodecError as exc:
            raise exc.naming(self.where) from None

    def value_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                   ) -> torch.Tensor:
        try:
            return self.inner.value_into(lo, hi, start, out)
        except CodecError as exc:
            raise exc.naming(self.where) from None

    def value_and_norm_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                            ) -> float:
        try:
            return self.inner.value_and_norm_into(lo, hi, start, out)
        except CodecError as exc:
            raise exc.naming(self.where) from None


class DecodedCheckpoint(Checkpoint):
    """A compressed contribution opened against its base: its tensors as ``DecodedFile``
    reads them; its hash and signature over the file as stored."""

    def __init__(self, real: Checkpoint, base: Checkpoint, ring: int = 3) -> None:
        self.stored = real
        where = str(real.path)
        view = DecodedFile(real.file, codec_of(real.header.codec, where), base.file, where,
                           ring)
        super().__init__(real.path, real.header, view)  # type: ignore[arg-type]

    def signature(self) -> bytes | None:
        return self.stored.signature()

    def hash_and_verify(self) -> tuple[str, SignatureCheck]:
        return self.stored.hash_and_verify()


def open_decoded(e: Checkpoint, base: Checkpoint | None, ring: int = 3) -> Checkpoint:
    """``e`` as the merge reads it: itself when stored whole (codec ``none``), else its
    decoded view against ``base``, without which it cannot be decoded (``ring``: the
    merge's piece buffers an edge, its prefetch + 3)."""
    if e.header.codec_name == "none":
        return e
    if base is None:
        raise FedrcError(f"{e.path}: is stored with codec {e.header.codec_name}: merging it "
                         "needs --base (the global its delta is taken against)")
    return DecodedCheckpoint(e, base, ring)


def check_codec(header: Header, federation: CodecRecord | None, where: str,
                source: str = "as the base records it") -> None:
    """A contribution's codec is its federation's (``federation``; None: ``none``)."""
    want = "none" if federation is None else federation.text()
    have = "none" if header.codec is None else header.codec.text()
    if have != want:
        raise FedrcError(f"{where}: codec {have} is not this federation's ({want}, "
                         f"{source})")
