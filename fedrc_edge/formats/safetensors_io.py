"""Bounded reading and streaming writing of the safetensors format.

The official ``safetensors`` package reads and writes whole state dicts at once; ``merge``
must stream tensor by tensor across many files with memory bounded by about one checkpoint,
and must bound every size it reads before trusting it. So the container layout (8-byte
little-endian header length, JSON header, raw little-endian tensor bytes) is handled here;
the tests check both directions against the official package.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

from ..errors import FedrcError
from ..files import bounded_json, storage
from .signing import SIGNATURE_BYTES, SIGNATURE_TENSOR, SigningKey

if TYPE_CHECKING:
    import torch

MAX_HEADER_BYTES = 64 * 1024 * 1024
MAX_TENSORS = 200_000
MAX_DIMS = 8

ITEMSIZE = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
            "U8": 1, "BOOL": 1}
_TORCH_NAMES = {"F64": "float64", "F32": "float32", "F16": "float16", "BF16": "bfloat16",
                "I64": "int64", "I32": "int32", "I16": "int16", "I8": "int8", "U8": "uint8",
                "BOOL": "bool"}


def torch_dtype(name: str) -> torch.dtype:
    """The torch dtype of a safetensors dtype name (torch is imported only here and in the
    other tensor functions: reading headers needs no torch)."""
    import torch

    dtype: torch.dtype = getattr(torch, _TORCH_NAMES[name])
    return dtype


def dtype_name(dtype: torch.dtype) -> str:
    """The safetensors name of a torch dtype."""
    for name, attr in _TORCH_NAMES.items():
        if str(dtype) == f"torch.{attr}":
            return name
    raise FedrcError(f"dtype {dtype} cannot be stored")


@dataclass(frozen=True)
class TensorInfo:
    """One tensor's entry in a safetensors header; offsets are relative to the data area."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    start: int
    end: int

    @property
    def nbytes(self) -> int:
        return self.end - self.start


def _itemsize(dtype: str) -> int:
    return ITEMSIZE[dtype]


class SafetensorsFile:
    """An open safetensors file whose header has been checked against the file's real size."""

    def __init__(self, path: str | Path, max_header_bytes: int = MAX_HEADER_BYTES) -> None:
        self.path = storage.location(path)
        self.max_header_bytes = max_header_bytes
        self.source = storage.Source(self.path)
        try:
            self.size = self.source.size
            self.header_bytes, self.metadata, self.tensors = self._parse()
        except BaseException:
            self.source.close()
            raise
        self.data_offset = 8 + len(self.header_bytes)
        self.by_name = {t.name: t for t in self.tensors}

    def _parse(self) -> tuple[bytes, dict[str, str], list[TensorInfo]]:
        where = str(self.path)
        head = self.source.pread(8, 0)
        if len(head) < 8:
            raise FedrcError(f"{where}: not a safetensors file (too short)")
        (hlen,) = struct.unpack("<Q", head)
        if hlen > self.max_header_bytes and 8 + hlen <= self.size:
            raise FedrcError(f"{where}: header of {hlen} bytes is over the limit of "
                             f"{self.max_header_bytes}")
        if hlen < 2 or hlen > self.max_header_bytes or 8 + hlen > self.size:
            raise FedrcError(f"{where}: not a safetensors file (header length {hlen} is invalid)")
        raw = self.source.pread(hlen, 8)
        if len(raw) != hlen or not raw.startswith(b"{"):
            raise FedrcError(f"{where}: not a safetensors file (bad header)")
        metadata, tensors = parse_header_json(where, raw, self.size - 8 - hlen)
        return raw, metadata, tensors

    def read_bytes(self, info: TensorInfo, start: int = 0, end: int | None = None
                   ) -> bytearray:
        """Bytes [start, end) of a tensor, read straight into a writable buffer."""
        stop = info.nbytes if end is None else end
        if not 0 <= start <= stop <= info.nbytes:
            raise FedrcError(f"{self.path}: byte range outside tensor {info.name!r}")
        data = bytearray(stop - start)
        self.read_into(info, start, memoryview(data))
        return data

    def read_into(self, info: TensorInfo, start: int, view: memoryview) -> memoryview:
        """Bytes [start, start + len(view)) of a tensor into ``view`` (a buffer the caller
        reuses: no allocation, no zeroing); returns ``view``."""
        if not 0 <= start <= start + len(view) <= info.nbytes:
            raise FedrcError(f"{self.path}: byte range outside tensor {info.name!r}")
        rest = view
        pos = self.data_offset + info.start + start
        while rest:
            got = self.source.pread_into(rest, pos)
            if not got:
                raise FedrcError(f"{self.path}: file changed while reading {info.name!r}")
            rest = rest[got:]
            pos += got
        return view

    def read(self, name: str) -> torch.Tensor:
        info = self.by_name.get(name)
        if info is None:
            raise FedrcError(f"{self.path}: no tensor {name!r}")
        return bytes_to_tensor(self.read_bytes(info), info)

    def iter_tensors(self) -> Iterator[tuple[str, torch.Tensor]]:
        for info in self.tensors:
            yield info.name, bytes_to_tensor(self.read_bytes(info), info)

    def close(self) -> None:
        self.source.close()

    def __enter__(self) -> SafetensorsFile:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()



def parse_header_json(where: str, raw: bytes, data_size: int
                      ) -> tuple[dict[str, str], list[TensorInfo]]:
    """A safetensors header's metadata and tensors (by offset), every entry bounded and the
    tensors checked to tile a data area of ``data_size`` bytes exactly."""
    try:
        header = bounded_json.loads(raw.decode("utf-8"))
    except ValueError as exc:  # UnicodeDecodeError, JSONDecodeError, JsonLimitError
        raise FedrcError(f"{where}: safetensors header is not valid JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise FedrcError(f"{where}: safetensors header is not an object")
    metadata = header.pop("__metadata__", {}) or {}
    if not isinstance(metadata, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()
    ):
        raise FedrcError(f"{where}: safetensors __metadata__ must map strings to strings")
    if len(header) > MAX_TENSORS:
        raise FedrcError(f"{where}: too many tensors ({len(header)})")
    tensors = []
    for name, entry in header.items():
        tensors.append(_tensor_info(where, name, entry, data_size))
    tensors.sort(key=lambda t: t.start)
    pos = 0
    for t in tensors:
        if t.start != pos:
            raise FedrcError(f"{where}: tensor {t.name!r} overlaps or leaves a gap")
        pos = t.end
    if pos != data_size:
        raise FedrcError(f"{where}: data area is {data_size} bytes, tensors cover {pos}")
    return metadata, tensors


def _tensor_info(where: str, name: str, entry: object, data_size: int) -> TensorInfo:
    if not isinstance(entry, dict):
        raise FedrcError(f"{where}: tensor {name!r} has a malformed entry")
    dtype, shape, offsets = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
    if dtype not in ITEMSIZE:
        raise FedrcError(f"{where}: tensor {name!r} has unsupported dtype {dtype!r}")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_DIMS
        or not all(isinstance(d, int) and 0 <= d < 2**40 for d in shape)
    ):
        raise FedrcError(f"{where}: tensor {name!r} has an invalid shape")
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(isinstance(o, int) for o in offsets)
        or not 0 <= offsets[0] <= offsets[1] <= data_size
    ):
        raise FedrcError(f"{where}: tensor {name!r} has offsets outside the file")
    count = 1
    for d in shape:
        count *= d
    if count * _itemsize(dtype) != offsets[1] - offsets[0]:
        raise FedrcError(f"{where}: tensor {name!r} size does not match its shape")
    return TensorInfo(name, dtype, tuple(shape), offsets[0], offsets[1])


def bytes_to_tensor(data: bytearray, info: TensorInfo) -> torch.Tensor:
    """A tensor sharing ``data``'s memory (little-endian, as the format stores it)."""
    import torch

    if info.nbytes == 0:
        return torch.empty(info.shape, dtype=torch_dtype(info.dtype))
    flat = torch.frombuffer(data, dtype=torch_dtype(info.dtype))
    return flat.reshape(info.shape)


def bytes_to_flat(data: bytearray | memoryview, dtype: str) -> torch.Tensor:
    """A flat tensor sharing ``data``'s memory."""
    import torch

    if not data:
        return torch.empty(0, dtype=torch_dtype(dtype))
    return torch.frombuffer(data, dtype=torch_dtype(dtype))


def tensor_bytes(t: torch.Tensor) -> memoryview:
    """A view of the tensor's bytes for writing (no copy when already contiguous on CPU)."""
    import torch

    t = t.detach().contiguous().cpu()
    if t.numel() == 0:
        return memoryview(b"")
    return memoryview(t.reshape(-1).view(torch.uint8).numpy().data)


def plan(specs: list[tuple[str, str, tuple[int, ...]]], metadata: dict[str, str],
         reserve: int = 0) -> bytes:
    """The header bytes (8-byte aligned, plus ``reserve`` bytes of spaces) for tensors
    written in the given order."""
    header: dict[str, object] = {"__metadata__": metadata}
    pos = 0
    for name, dtype, shape in specs:
        count = 1
        for d in shape:
            count *= d
        end = pos + count * _itemsize(dtype)
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": [pos, end]}
        pos = end
    raw = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    raw += b" " * reserve
    return raw + b" " * (-len(raw) % 8)


class StreamWriter:
    """Writes a safetensors file tensor by tensor, atomically.

    The header is written first; ``finish`` may rewrite it with metadata known only at the
    end (e.g. hashes of inputs read while streaming) as long as it is not longer: the
    remaining room is padded with spaces, which the format allows.
    """

    def __init__(
        self,
        path: str | Path,
        specs: list[tuple[str, str, tuple[int, ...]]],
        metadata: dict[str, str],
        force: bool = False,
        signer: SigningKey | None = None,
        reserve: int = 0,
    ) -> None:
        """``signer`` appends the signature tensor (formats/checkpoint.md §7); ``reserve``
        leaves that many header bytes of room for metadata known only at ``finish``."""
        self.signer = signer
        self.specs = specs + ([(SIGNATURE_TENSOR, "U8", (SIGNATURE_BYTES,))] if signer else [])
        self._next = 0
        self._partial = 0
        self._header = plan(self.specs, metadata, reserve)
        self._out = storage.output(storage.location(path), force=force)
        try:
            self._out.write(struct.pack("<Q", len(self._header)) + self._header)
        except BaseException:
            self._out.abort()
            raise

    @property
    def size(self) -> int:
        """The finished file's length in bytes (fixed once planned: the header is padded
        to its reserved room)."""
        data = 0
        for _, dtype, shape in self.specs:
            count = 1
            for d in shape:
                count *= d
            data += count * _itemsize(dtype)
        return 8 + len(self._header) + data

    def write(self, tensor: torch.Tensor) -> None:
        name, dtype, shape = self.specs[self._next]
        if dtype_name(tensor.dtype) != dtype or tuple(tensor.shape) != shape:
            raise FedrcError(f"tensor {name!r} does not match its planned dtype and shape")
        self._out.write(tensor_bytes(tensor))
        self._next += 1

    def write_part(self, part: torch.Tensor, last: bool) -> None:
        """Stream the next tensor in pieces (flat, in its planned dtype); ``last`` ends it."""
        name, dtype, shape = self.specs[self._next]
        if dtype_name(part.dtype) != dtype:
            raise FedrcError(f"tensor {name!r} does not match its planned dtype")
        data = tensor_bytes(part)
        self._partial += len(data)
        self._out.write(data)
        if last:
            count = 1
            for d in shape:
                count *= d
            if self._partial != count * _itemsize(dtype):
                raise FedrcError(f"tensor {name!r} was not written whole")
            self._partial = 0
            self._next += 1

    def finish(self, metadata: dict[str, str] | None = None, digest: bool = False,
               publish: bool = True) -> str | None:
        """Complete the file (see class doc); with ``digest``, return its sha256. A signed
        file is signed here, over every byte before the signature. With ``publish=False``
        the file is durable but not yet in place: call ``publish`` (or ``abort``) later."""
        if self._next != len(self.specs) - (1 if self.signer else 0):
            raise FedrcError("not every planned tensor was written")
        if metadata is not None:
            header = plan(self.specs, metadata)
            if len(header) > len(self._header):
                raise FedrcError("final safetensors header outgrew its reserved room")
            header = header.rstrip(b" ") + b" " * (len(self._header) - len(header.rstrip(b" ")))
            self._out.pwrite(header, 8)
        if self.signer is None:
            sha = self._out.seal(digest)
        else:
            prefix = self._out.hash_prefix(sync=True)
            signature = self.signer.sign_digest(prefix.digest())
            self._out.write(signature)
            prefix.update(signature)
            self._out.seal(False)
            sha = prefix.hexdigest() if digest else None
        if publish:
            self._out.publish()
        return sha

    def publish(self) -> None:
        """Put a file finished with ``publish=False`` in place."""
        self._out.publish()

    def abort(self) -> None:
        self._out.abort()


def write_file(
    path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str], force: bool,
    signer: SigningKey | None = None, publish: bool = True, digest: bool = True,
) -> tuple[str | None, StreamWriter]:
    """Write a whole dict of tensors (in sorted name order) atomically; returns the file's
    sha256 (None without ``digest``) and its writer (with ``publish=False``, still to be
    published or aborted)."""
    specs = [(n, dtype_name(t.dtype), tuple(t.shape)) for n, t in sorted(tensors.items())]
    writer = StreamWriter(path, specs, metadata, force=force, signer=signer)
    try:
        for name, _, _ in specs:
            writer.write(tensors[name])
        sha = writer.finish(digest=digest, publish=publish)
    except BaseException:
        writer.abort()
        raise
    return sha, writer
