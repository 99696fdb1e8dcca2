"""A damaged chunk costs only its own pairs (issue 48), on logs written by the official
MCAP writers (mcap's ``Writer`` with ROS 2 CDR from ``mcap_ros2``), with and without a
summary section, zstd, lz4 and uncompressed. Which message sits in which chunk is read
from the intact file with the mcap library's own stream reader and ``breakup_chunk``;
where each chunk's bytes lie, by walking the top-level records as the MCAP spec frames
them (opcode, u64 length). Neither uses the tool's reader.

Before the fix, a byte flipped in chunk 0 (which defines the channels) cost every pair of
the file, uncounted: the channels the summary repeats were not read."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import breakup_chunk
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer
from mcap_ros2._dynamic import serialize_dynamic

from fedrc_edge.vehicle_logs.limits import DecodeLimits
from fedrc_edge.vehicle_logs.reader import FileReport, VehicleLog

IMAGE_DEF = (  # sensor_msgs/msg/Image as ROS 2 defines it, with its dependencies
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data\n"
    + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
PAIRS = 12
H, W = 24, 32
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


def _write(path: Path, compression: str, summary: bool, chunk_size: int = 5000) -> None:
    rng = np.random.default_rng(7)
    encode = serialize_dynamic("sensor_msgs/msg/Image", IMAGE_DEF)["sensor_msgs/msg/Image"]
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=COMPRESSIONS[compression],
                   repeat_channels=summary, repeat_schemas=summary,
                   index_types=IndexType.ALL if summary else IndexType.NONE,
                   use_statistics=summary, use_summary_offsets=summary)
        w.start("ros2", "test")
        schema = w.register_schema("sensor_msgs/msg/Image", "ros2msg", IMAGE_DEF.encode())
        image = w.register_channel("/camera/image", "cdr", schema)
        mask = w.register_channel("/camera/labels", "cdr", schema)
        for i in range(PAIRS):
            stamp = 1_700_000_000_000_000_000 + i * 50_000_000
            head = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9},
                    "frame_id": "cam"}
            rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            labels = rng.integers(0, 11, (H, W), dtype=np.uint8)
            for channel, arr, enc in ((image, rgb, "rgb8"), (mask, labels, "mono8")):
                data = encode({"header": head, "height": H, "width": W, "encoding": enc,
                               "is_bigendian": 0, "step": arr.strides[0],
                               "data": arr.tobytes()})
                w.add_message(channel, stamp, data, stamp)
        w.finish()


def _chunks(data: bytes) -> list[tuple[int, int, list[int]]]:
    """Each chunk's records area (start, end) in the file and the stamps of its messages,
    in file order."""
    spans = []
    pos = 8
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if opcode == 0x06:  # Chunk: start, end, uncompressed size, crc, compression, records
            (clen,) = struct.unpack_from("<I", data, pos + 9 + 28)
            records = pos + 9 + 32 + clen + 8
            spans.append((records, pos + 9 + length))
        if opcode == 0x02:  # Footer
            break
        pos += 9 + length
    stamps = []
    for rec in StreamReader(io.BytesIO(data), emit_chunks=True).records:
        if isinstance(rec, Chunk):
            stamps.append([r.log_time for r in breakup_chunk(rec) if isinstance(r, Message)])
    assert len(stamps) == len(spans)
    return [(a, b, s) for (a, b), s in zip(spans, stamps, strict=True)]


def _flipped(tmp: Path, data: bytes, chunks: list[tuple[int, int, list[int]]], k: int
             ) -> tuple[FileReport, int]:
    """The report of the log with the middle byte of chunk k's records flipped, and the
    pairs it should keep: those whose two messages (one stamp) lie in intact chunks."""
    start, end, _ = chunks[k]
    damaged = bytearray(data)
    damaged[(start + end) // 2] ^= 0xFF
    bad = tmp / f"bad-{k}.mcap"
    bad.write_bytes(bytes(damaged))
    intact = [t for j, (_, _, s) in enumerate(chunks) if j != k for t in s]
    return _read(bad).report, sum(intact.count(t) == 2 for t in set(intact))


def _read(path: Path, limits: DecodeLimits | None = None) -> VehicleLog:
    log = VehicleLog(path, limits=limits or DecodeLimits())
    for _ in log.frames():
        pass
    return log


@pytest.mark.parametrize("compression", list(COMPRESSIONS))
@pytest.mark.parametrize("summary", [True, False], ids=["summary", "no-summary"])
def test_one_flipped_byte_costs_only_its_chunks_pairs(tmp_path: Path, compression: str,
                                                      summary: bool) -> None:
    path = tmp_path / "log.mcap"
    _write(path, compression, summary)
    data = path.read_bytes()
    chunks = _chunks(data)
    assert len(chunks) >= 4, "the log must span several chunks"
    assert _read(path).report.pairs == PAIRS
    total = sum(len(s) for _, _, s in chunks)
    assert total == 2 * PAIRS
    for k, (_, _, stamps) in enumerate(chunks):
        rep, expected = _flipped(tmp_path, data, chunks, k)
        assert rep.chunks_lost == 1, (k, rep.damage)
        if summary or k > 0:
            assert rep.pairs == expected, (k, rep.pairs, expected, rep.damage)
            assert rep.unknown_channel == 0
        else:  # chunk 0 alone defined the channels and nothing repeats them: counted
            assert rep.pairs == 0
            assert rep.unknown_channel == total - len(stamps)
            assert "unknown-channel" in [d.get("kind") for d in rep.damage]


@pytest.mark.parametrize("compression", list(COMPRESSIONS))
def test_max_chunk_bytes_bounds_the_uncompressed_records_for_every_compression(
        tmp_path: Path, compression: str) -> None:
    """One chunk holding the whole log: read whole at --max-chunk-bytes equal to its
    declared uncompressed size, lost (and counted) one byte below, the same for zstd, lz4
    and none (before, an uncompressed chunk was measured with its header and lost at a
    limit a zstd chunk of the same records passed)."""
    path = tmp_path / "one.mcap"
    _write(path, compression, True, chunk_size=1 << 24)
    chunk = next(r for r in StreamReader(io.BytesIO(path.read_bytes()),
                                         emit_chunks=True).records if isinstance(r, Chunk))
    size = chunk.uncompressed_size
    assert _read(path, DecodeLimits(max_chunk_bytes=size)).report.pairs == PAIRS
    assert _read(path, DecodeLimits(max_chunk_bytes=size + 1)).report.pairs == PAIRS
    rep = _read(path, DecodeLimits(max_chunk_bytes=size - 1)).report
    assert rep.pairs == 0 and rep.chunks_lost == 1, rep.damage


def _foxglove(path: Path) -> None:
    """The Foxglove SDK's writer: RawImage on both topics, small chunks with CRCs (without
    them a flipped byte inside a zstd block can decompress to other bytes unseen)."""
    import foxglove
    from foxglove.channels import RawImageChannel
    from foxglove.mcap import MCAPWriteOptions
    from foxglove.messages import RawImage, Timestamp

    rng = np.random.default_rng(3)
    with foxglove.open_mcap(path, writer_options=MCAPWriteOptions(
            chunk_size=5000, calculate_chunk_crcs=True)):
        ci, cm = RawImageChannel("/camera/image"), RawImageChannel("/camera/labels")
        for i in range(PAIRS):
            stamp = 1_700_000_000_000_000_000 + i * 50_000_000
            t = Timestamp(sec=stamp // 10**9, nsec=stamp % 10**9)
            rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            labels = rng.integers(0, 11, (H, W), dtype=np.uint8)
            ci.log(RawImage(timestamp=t, frame_id="c", width=W, height=H, encoding="rgb8",
                            step=W * 3, data=rgb.tobytes()), log_time=stamp)
            cm.log(RawImage(timestamp=t, frame_id="c", width=W, height=H, encoding="mono8",
                            step=W, data=labels.tobytes()), log_time=stamp)


def _rosbags(path: Path) -> Path:
    """rosbags' rosbag2 writer (MCAP storage); frames large enough for several of its
    chunks. Returns the .mcap inside the bag folder."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    image = ts.types["sensor_msgs/msg/Image"]
    header = ts.types["std_msgs/msg/Header"]
    time = ts.types["builtin_interfaces/msg/Time"]
    rng = np.random.default_rng(5)
    h, w = 240, 320
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as bag:
        ci = bag.add_connection("/camera/image", image.__msgtype__, typestore=ts)
        cm = bag.add_connection("/camera/labels", image.__msgtype__, typestore=ts)
        for i in range(PAIRS):
            stamp = 1_700_000_000_000_000_000 + i * 50_000_000
            hdr = header(stamp=time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="c")
            rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            labels = rng.integers(0, 11, (h, w), dtype=np.uint8)
            for conn, arr, enc in ((ci, rgb, "rgb8"), (cm, labels, "mono8")):
                msg = image(header=hdr, height=h, width=w, encoding=enc, is_bigendian=0,
                            step=arr.strides[0], data=arr.reshape(-1))
                bag.write(conn, stamp, ts.serialize_cdr(msg, image.__msgtype__))
    (found,) = path.glob("*.mcap")
    return found


@pytest.mark.parametrize("writer", ["foxglove-sdk", "rosbags"])
def test_one_flipped_byte_costs_only_its_chunks_pairs_with_other_writers(
        tmp_path: Path, writer: str) -> None:
    if writer == "foxglove-sdk":
        pytest.importorskip("foxglove", reason="foxglove-sdk is in the test extras")
        path = tmp_path / "log.mcap"
        _foxglove(path)
    else:
        pytest.importorskip("rosbags", reason="rosbags is in the test extras")
        path = _rosbags(tmp_path / "bag")
    data = path.read_bytes()
    chunks = _chunks(data)
    assert len(chunks) >= 2, "the log must span several chunks"
    assert _read(path).report.pairs == PAIRS
    checked = [r.uncompressed_crc != 0 or r.compression != "" for r in StreamReader(
        io.BytesIO(data), emit_chunks=True).records if isinstance(r, Chunk)]
    for k in range(len(chunks)):
        rep, expected = _flipped(tmp_path, data, chunks, k)
        if not checked[k]:  # no CRC, no compression: the flip is found only where it
            # breaks a record's framing inside the chunk; it costs at most the chunk
            assert expected <= rep.pairs <= PAIRS
            continue
        assert rep.chunks_lost == 1, (k, rep.damage)
        assert rep.pairs == expected, (k, rep.damage)
        assert rep.unknown_channel == 0
