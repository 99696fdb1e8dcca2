"""Damage-tolerant scanning of MCAP records.

Record bodies are parsed with the ``mcap`` package's record classes; only the top-level
framing (opcode, length, body) is walked here, because the package's readers stop at the
first damaged byte, while a vehicle log cut by a power loss or with one bad chunk still holds
good data. Rules (formats/vehicle-log.md, "Damaged logs"):

- a bad chunk (CRC mismatch, undecompressable) costs that chunk; framing goes on after it;
- broken framing (a cut file, a garbage length) stops the linear walk; when the file's
  summary has a chunk index, the walk resumes at the next indexed chunk;
- a chunk cut by the end of the file yields every complete record inside it.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata, Schema

from ..errors import FedrcError
from ..files.storage import PEEK_BLOCK, DigestingReader, Location, Source, location
from .limits import DEFAULT_LIMITS, DecodeLimits

MAGIC = b"\x89MCAP0\r\n"
CHUNK_RECORDS = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)  # all a chunk may hold
USER_OPCODES = 0x80  # 0x80-0xFF are user records, skipped by every reader
_PIECE = 1 << 20


@dataclass
class Damage:
    """One loss in one file, in words a user can act on; ``kind`` names a loss that
    readers count apart (``unknown-channel``: messages whose channel's definition was
    lost with a damaged chunk)."""

    offset: int
    what: str
    kind: str | None = None

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {"offset": self.offset, "what": self.what}
        if self.kind is not None:
            out["kind"] = self.kind
        return out


@dataclass
class ScanResult:
    """Everything recovered from one file besides its messages."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # the last of a name
    # the first of each name met before any broken framing: what peek_metadata returns
    first_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    framing_broken: bool = False
    size: int = 0  # of the file, in bytes
    damage: list[Damage] = field(default_factory=list)
    chunks: int = 0
    chunks_lost: int = 0
    complete: bool = False  # the footer was reached
    # messages dropped because no intact record defines their channel (or its schema)
    unknown_channel: int = 0
    # the summary's Schema and Channel records, read once the first message of an unknown
    # channel is met (a chunk that defined it was lost); None: not read yet
    summary: tuple[dict[int, Schema], dict[int, Channel]] | None = None
    load_summary: Any = None  # () -> the summary's (schemas, channels), set by the walk


def record_bound(opcode: int, limit: int) -> int:
    """The longest top-level record read whole under ``--max-chunk-bytes`` = ``limit``. The
    limit bounds a chunk's records as they are once decompressed (its declared
    ``uncompressed_size``, checked before decompressing), the same for every compression;
    the chunk record around them may be longer by its header and by the worst-case
    expansion of zstd and lz4 on incompressible data (under 1/128 of the size and 4 KiB).
    Any other record is bounded by the limit itself."""
    return limit + limit // 128 + 4096 if opcode == Opcode.CHUNK else limit


def _parse(opcode: int, body: bytes | bytearray) -> object | None:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    if opcode == Opcode.CHUNK:
        return Chunk.read(stream)
    return None


def _inner_records(data: bytes | bytearray, limits: DecodeLimits, problems: list[str]
                   ) -> Iterator[tuple[int, bytes | bytearray]]:
    """Complete (opcode, body) pairs of a chunk's record area; stops at a cut record, at an
    opcode no chunk may hold (a run of zero bytes is one) and after
    ``limits.max_chunk_records`` records, saying why in ``problems``."""
    pos, end, count = 0, len(data), 0
    while pos + 9 <= end:
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if pos + 9 + length > end:
            return
        if opcode not in CHUNK_RECORDS and opcode < USER_OPCODES:
            problems.append(f"opcode {opcode:#04x} cannot stand in a chunk; the rest of the "
                            "chunk is skipped")
            return
        count += 1
        if count > limits.max_chunk_records:
            problems.append(f"more than {limits.max_chunk_records} records in one chunk; the "
                            "rest of the chunk is skipped")
            return
        if opcode < USER_OPCODES:
            yield opcode, data[pos + 9 : pos + 9 + length]
        pos += 9 + length


def _decompress(compression: str, data: bytes, size: int, partial: bool,
                limits: DecodeLimits) -> bytes | bytearray:
    """A chunk's records, never more than the ``size`` it declares (itself bounded by
    ``limits.max_chunk_bytes``), streamed in pieces so memory follows the real output; with
    ``partial``, the prefix a cut chunk still yields."""
    if size > limits.max_chunk_bytes:
        raise ValueError(f"chunk declares {size} uncompressed bytes, above the limit of "
                         f"{limits.max_chunk_bytes} (--max-chunk-bytes)")
    out: bytes | bytearray
    if compression == "":
        out = data
    elif compression == "zstd":
        out = _zstd(data, size)
    elif compression == "lz4":
        out = _lz4(data, size, partial)
    else:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    if len(out) > size:
        raise ValueError(f"chunk decompresses beyond its declared {size} bytes")
    if not partial and len(out) != size:
        raise ValueError(f"chunk decompresses to {len(out)} bytes, it declares {size}")
    return out


def _zstd(data: bytes, size: int) -> bytearray:
    # ZstdDecompressor.decompress trusts the frame's own content size over max_output_size
    # (a 23 KB frame declaring 1 TiB raised MemoryError), so the streaming reader is used.
    reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
    out = bytearray()
    while len(out) <= size:
        piece = reader.read(min(_PIECE, size + 1 - len(out)))
        if not piece:
            break
        out += piece
    return out  # no copy: the chunk's records are read straight from this buffer


def _lz4(data: bytes, size: int, partial: bool) -> bytearray:
    dec = lz4.frame.LZ4FrameDecompressor()
    out = bytearray(dec.decompress(data, max_length=min(_PIECE, size + 1)))
    while len(out) <= size and not dec.eof and not dec.needs_input:
        piece = dec.decompress(b"", max_length=min(_PIECE, size + 1 - len(out)))
        if not piece:
            break
        out += piece
    if not partial and not dec.eof and len(out) <= size:
        raise ValueError("lz4 frame is cut short")
    return out


def _partial_chunk(body: bytes) -> tuple[str, bytes, int] | None:
    """(compression, available record bytes, uncompressed size) of a chunk cut short."""
    if len(body) < 32:
        return None
    (size,) = struct.unpack_from("<Q", body, 16)
    (clen,) = struct.unpack_from("<I", body, 28)
    start = 32 + clen + 8
    if len(body) < start:
        return None
    compression = body[32 : 32 + clen].decode("utf-8", "replace")
    return compression, body[start:], size


def _summary_records(fh: IO[bytes] | DigestingReader, size: int, limits: DecodeLimits
                     ) -> tuple[list[int], dict[int, Schema], dict[int, Channel]]:
    """The summary section's chunk start offsets (from its chunk indexes) and its Schema
    and Channel records (MCAP writers repeat them there, so that a reader whose chunk
    defining them is lost still knows every channel); empty when there is no usable
    summary. Walked here with every length checked against the file and the limits: the
    mcap package's summary reader reads a record's declared length in one allocation (a
    damaged length of 2^60 raised MemoryError)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    tail = len(MAGIC) + 9 + 20
    if size < len(MAGIC) + tail:
        return [], schemas, channels
    fh.seek(size - tail)
    footer = fh.read(tail)
    if footer[-len(MAGIC):] != MAGIC or footer[0] != Opcode.FOOTER:
        return [], schemas, channels
    (summary_start,) = struct.unpack_from("<Q", footer, 9)
    end = size - tail
    if not len(MAGIC) <= summary_start < end:
        return [], schemas, channels
    offsets = []
    pos = summary_start
    while pos + 9 <= end:
        fh.seek(pos)
        head = fh.read(9)
        (length,) = struct.unpack_from("<Q", head, 1)
        if pos + 9 + length > end:
            return [], {}, {}
        if head[0] == Opcode.CHUNK_INDEX and length >= 24:
            body = fh.read(24)
            (start,) = struct.unpack_from("<Q", body, 16)
            if len(MAGIC) <= start < size:
                offsets.append(start)
        elif head[0] in (Opcode.SCHEMA, Opcode.CHANNEL) and length <= limits.max_chunk_bytes:
            try:
                rec = _parse(head[0], fh.read(length))
            except (McapError, ValueError, struct.error, UnicodeDecodeError):
                rec = None  # a damaged definition defines nothing
            if isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Channel):
                channels.setdefault(rec.id, rec)
        pos += 9 + length
    return sorted(offsets), schemas, channels


def _summary_chunk_offsets(fh: IO[bytes] | DigestingReader, size: int,
                           limits: DecodeLimits) -> list[int]:
    return _summary_records(fh, size, limits)[0]


def scan(path: str | Path, result: ScanResult, limits: DecodeLimits = DEFAULT_LIMITS,
         digest: Any = None) -> Iterator[tuple[Channel, Message]]:
    """Yield (channel, message) in file order, filling ``result`` as it goes; with
    ``digest`` (a hashlib object), the file's bytes are hashed in the same pass, complete
    once the iteration ends."""
    p = location(path)
    with Source(p) as src:
        result.size = src.size
        if digest is None:
            yield from _walk(src.stream, src.size, p, result, limits)
            return
        reader = DigestingReader(src.stream, digest, src.size)
        yield from _walk(reader, src.size, p, result, limits)
        reader.finish()


def _walk(fh: IO[bytes] | DigestingReader, size: int, p: Location, result: ScanResult,
          limits: DecodeLimits) -> Iterator[tuple[Channel, Message]]:
    """The records of an opened log, in file order (see the module's rules)."""
    head = fh.read(8)
    if head != MAGIC:
        from ..files.sniff import SNIFF_BYTES, known_kind

        fh.seek(0)
        kind = known_kind(fh.read(SNIFF_BYTES))
        raise FedrcError(f"{p}: " + (f"is {kind}, not an MCAP file" if kind else
                                     "not an MCAP file"))
    result.load_summary = lambda: _summary_records(fh, size, limits)[1:]
    try:
        yield from _records(fh, size, p, result, limits)
    finally:
        if result.unknown_channel:
            lost = [d.offset for d in result.damage if d.what.startswith("chunk lost")]
            result.damage.append(Damage(
                lost[0] if lost else 0, f"{result.unknown_channel} message(s) "
                "skipped: no intact record defines their channel (the chunk that did was "
                "lost, and the summary does not repeat it)", "unknown-channel"))


def _records(fh: IO[bytes] | DigestingReader, size: int, p: Location, result: ScanResult,
             limits: DecodeLimits) -> Iterator[tuple[Channel, Message]]:
    indexed: list[int] | None = None
    pos = 8
    while True:
        fh.seek(pos)
        head = fh.read(9)
        if len(head) == 0:
            result.damage.append(Damage(pos, "file ends without a footer (truncated)"))
            return
        broken = ""
        if len(head) < 9:
            broken = "file cut inside a record header (truncated)"
        else:
            opcode = head[0]
            (length,) = struct.unpack_from("<Q", head, 1)
            if length > record_bound(opcode, limits.max_chunk_bytes):
                broken = (f"record length {length} above the limit of "
                          f"{limits.max_chunk_bytes} (--max-chunk-bytes)")
            elif pos + 9 + length > size:
                broken = "file cut inside a record (truncated)"
                if opcode == Opcode.CHUNK:
                    yield from _salvage(fh.read(size - pos - 9), result, pos, limits)
        if broken:
            result.framing_broken = True
            if indexed is None:
                indexed = _summary_chunk_offsets(fh, size, limits)
            nxt = [o for o in indexed if o > pos]
            result.damage.append(Damage(pos, broken + (
                f"; resuming at the next indexed chunk (byte {nxt[0]})" if nxt else "")))
            if not nxt:
                return
            pos = nxt[0]
            continue
        body = fh.read(length)
        pos += 9 + length
        if opcode == Opcode.FOOTER:
            result.complete = True
            return
        if opcode == Opcode.DATA_END:
            continue
        try:
            record = _parse(opcode, body)
        except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
            result.damage.append(Damage(pos - 9 - length, f"unreadable record: {exc}"))
            continue
        if isinstance(record, Chunk):
            yield from _chunk(record, result, pos - 9 - length, limits)
        else:
            yield from _record(record, result)


def _record(record: object, result: ScanResult) -> Iterator[tuple[Channel, Message]]:
    if isinstance(record, Schema):
        result.schemas[record.id] = record
    elif isinstance(record, Channel):
        result.channels[record.id] = record
    elif isinstance(record, Metadata):
        result.metadata[record.name] = dict(record.metadata)
        if not result.framing_broken:
            result.first_metadata.setdefault(record.name, dict(record.metadata))
    elif isinstance(record, Message):
        channel = result.channels.get(record.channel_id)
        if channel is None and result.summary is None and result.load_summary is not None:
            result.summary = result.load_summary()
            schemas, channels = result.summary
            for k, v in schemas.items():
                result.schemas.setdefault(k, v)
            for k, v in channels.items():
                result.channels.setdefault(k, v)
            channel = result.channels.get(record.channel_id)
        if channel is not None:
            yield channel, record
        else:
            result.unknown_channel += 1


def _chunk(chunk: Chunk, result: ScanResult, offset: int, limits: DecodeLimits
           ) -> Iterator[tuple[Channel, Message]]:
    result.chunks += 1
    try:
        data = _decompress(chunk.compression, chunk.data, chunk.uncompressed_size, False,
                           limits)
        if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            raise ValueError("CRC mismatch")
    except (ValueError, zstandard.ZstdError, RuntimeError) as exc:
        result.chunks_lost += 1
        result.damage.append(Damage(offset, f"chunk lost ({exc}); its messages are skipped"))
        return
    problems: list[str] = []
    for opcode, body in _inner_records(data, limits, problems):
        try:
            rec = _parse(opcode, body)
        except (McapError, ValueError, struct.error, UnicodeDecodeError):
            result.damage.append(Damage(offset, "unreadable record inside a chunk"))
            continue
        yield from _record(rec, result)
    result.damage.extend(Damage(offset, p) for p in problems)


def _salvage(body: bytes, result: ScanResult, offset: int, limits: DecodeLimits
             ) -> Iterator[tuple[Channel, Message]]:
    """The complete records of a chunk cut by the end of the file."""
    part = _partial_chunk(body)
    if part is None:
        return
    compression, data, size = part
    try:
        raw = _decompress(compression, data, size, True, limits)
    except (ValueError, zstandard.ZstdError, RuntimeError) as exc:
        result.damage.append(Damage(offset, f"cut chunk not salvaged ({exc})"))
        return
    result.chunks += 1
    problems: list[str] = []
    for opcode, rec_body in _inner_records(raw, limits, problems):
        try:
            rec = _parse(opcode, rec_body)
        except (McapError, ValueError, struct.error, UnicodeDecodeError):
            return
        yield from _record(rec, result)
    result.damage.extend(Damage(offset, p) for p in problems)


def peek_metadata(path: str | Path, name: str = "fedrc",
                  limits: DecodeLimits = DEFAULT_LIMITS) -> dict[str, str]:
    """The first metadata record called ``name``, found by walking top-level records only
    (no chunk is decompressed); empty when absent or past broken framing."""
    with Source(location(path), block=PEEK_BLOCK, prefetch=False) as src:
        fh, size = src.stream, src.size
        if fh.read(8) != MAGIC:
            return {}
        pos = 8
        while pos + 9 <= size:
            fh.seek(pos)
            head = fh.read(9)
            opcode = head[0]
            (length,) = struct.unpack_from("<Q", head, 1)
            if (length > limits.max_chunk_bytes or pos + 9 + length > size
                    or opcode == Opcode.FOOTER):
                return {}
            if opcode == Opcode.METADATA:
                try:
                    rec = _parse(opcode, fh.read(length))
                except (McapError, ValueError, struct.error, UnicodeDecodeError):
                    return {}
                if isinstance(rec, Metadata) and rec.name == name:
                    return dict(rec.metadata)
            pos += 9 + length
    return {}
