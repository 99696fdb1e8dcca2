"""The crafted inputs of issue #10, each a few KB, each once an edge taken down: now a
skipped frame or chunk with its reason, or one `error:` line with exit 3. They run in the
fuzz worker (tests/fuzzing.py) under a 4 GiB address-space limit, so an unbounded
allocation fails the test instead of the machine."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zstandard
from mcap.writer import CompressionType, Writer
from mcap_ros2.writer import Writer as Ros2Writer

from fedrc_edge.cli import main
from fedrc_edge.vehicle_logs.limits import DecodeLimits
from fedrc_edge.vehicle_logs.reader import VehicleLog
from fedrc_edge.vehicle_logs.writer import COMPRESSED_MSGDEF, IMAGE_MSGDEF

from .fuzzing import Worker

MAGIC = b"\x89MCAP0\r\n"


@pytest.fixture(scope="module")
def worker() -> Iterator[Worker]:
    w = Worker(timeout=60)
    yield w
    w.close()


# --- an MCAP writer by hand, from the spec, to build what no library would write ----------

def _rec(op: int, body: bytes) -> bytes:
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def _str(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def _prefix() -> bytes:
    schema = _rec(0x03, struct.pack("<H", 1) + _str("foxglove.RawImage") + _str("jsonschema")
                  + struct.pack("<I", 2) + b"{}")
    channel = _rec(0x04, struct.pack("<HH", 1, 1) + _str("/camera/image") + _str("json")
                   + struct.pack("<I", 0))
    return MAGIC + _rec(0x01, _str("") + _str("")) + schema + channel


def _chunk(records: bytes, compression: str, declared: int | None = None) -> bytes:
    if compression == "zstd":
        data = zstandard.ZstdCompressor().compress(records)
    else:
        data = records
    size = len(records) if declared is None else declared
    body = struct.pack("<QQQI", 0, 0, size, 0) + _str(compression) + struct.pack(
        "<Q", len(data)) + data
    return _rec(0x06, body)


def _footer() -> bytes:
    return _rec(0x02, struct.pack("<QQI", 0, 0, 0)) + MAGIC


def _zstd_bomb(content_size: int, blocks: int) -> bytes:
    """A zstd frame declaring ``content_size`` bytes, of RLE blocks of 128 KiB zeros."""
    frame = struct.pack("<I", 0xFD2FB528) + bytes([0xC0])  # FCS 8 bytes, single segment
    frame += struct.pack("<Q", content_size)
    for i in range(blocks):
        last = 1 if i == blocks - 1 else 0
        header = last | (1 << 1) | (131072 << 3)
        frame += struct.pack("<I", header)[:3] + b"\x00"
    return frame


def _write_log(tmp_path: Path, name: str, data: bytes) -> Path:
    folder = tmp_path / name / "veh-1"
    folder.mkdir(parents=True)
    p = folder / "drive.mcap"
    p.write_bytes(data)
    return p


def _run(worker: Worker, *argv: str) -> dict[str, Any]:
    res = worker.run(list(argv))
    assert res["code"] in (0, 3), res
    assert res["rss_kb"] < 3 << 20, res
    return res


def test_decompression_bombs_are_bounded(tmp_path: Path, worker: Worker) -> None:
    bomb = _zstd_bomb(1 << 40, 5000)  # 20 KB declaring 1 TiB, really 655 MB
    body = struct.pack("<QQQI", 0, 0, 4096, 0) + _str("zstd") + struct.pack("<Q", len(bomb))
    cases = {
        # the chunk says 4 KiB, the frame says 1 TiB: output stops at 4 KiB + 1
        "frame-lies": _prefix() + _rec(0x06, body + bomb) + _footer(),
        # a chunk that itself declares 1 TiB is refused before any decompression
        "chunk-declares-1tib": _prefix() + _chunk(b"\x00" * 64, "zstd", 1 << 40) + _footer(),
        # cut inside a chunk declaring 8 GiB: the salvage path is bounded too
        "cut-8gib": (_prefix() + _chunk(np.random.default_rng(0).bytes(4096), "zstd",
                                        8 << 30))[:-100],
        # 64 MiB of zeros: opcode 0 cannot stand in a chunk, so it stops at once
        "zeros": _prefix() + _chunk(b"\x00" * (64 << 20), "zstd") + _footer(),
    }
    for name, data in cases.items():
        p = _write_log(tmp_path, name, data)
        assert len(data) < 64 << 10, (name, len(data))
        res = _run(worker, "inspect", str(p), "--json")
        assert res["code"] == 0, (name, res)  # within the worker's hang bound
        doc = VehicleLog(p)
        list(doc.frames())
        whats = " ".join(d["what"] for d in doc.report.damage)
        expect = {"frame-lies": "chunk lost",
                  "chunk-declares-1tib": "above the limit of 1073741824",
                  "cut-8gib": "above the limit of 1073741824",
                  "zeros": "opcode 0x00 cannot stand in a chunk"}[name]
        assert expect in whats, (name, whats)


def test_a_chunk_of_tiny_records_is_bounded_in_time(tmp_path: Path) -> None:
    message = _rec(0x05, struct.pack("<HIQQ", 1, 0, 0, 0))  # valid, empty, on /camera/image
    p = _write_log(tmp_path, "tiny", _prefix() + _chunk(message * 5000, "") + _footer())
    log = VehicleLog(p, limits=DecodeLimits(max_chunk_records=1000))
    list(log.frames())
    assert log.report.image_messages == 1000
    assert any("more than 1000 records in one chunk" in d["what"] for d in log.report.damage)


def _ros2_log(tmp_path: Path, name: str, image: dict[str, Any] | None = None,
              mask_png: bytes | None = None, fmt: str = "png") -> Path:
    """One frame: a raw image with the given fields (else a PNG), and a mask."""
    folder = tmp_path / name / "veh-1"
    folder.mkdir(parents=True)
    p = folder / "drive.mcap"
    with open(p, "wb") as fh:
        w = Ros2Writer(fh)
        raw = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        comp = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_MSGDEF)
        hdr = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "cam"}
        good_png = cv2.imencode(".png", np.full((8, 8, 3), 7, np.uint8))[1].tobytes()
        if image is not None:
            w.write_message("/camera/image", raw, {"header": hdr, "is_bigendian": 0, **image},
                            log_time=1)
        else:
            w.write_message("/camera/image", comp, {"header": hdr, "format": "png",
                                                    "data": good_png}, log_time=1)
        mask = mask_png if mask_png is not None else cv2.imencode(
            ".png", np.ones((8, 8), np.uint8))[1].tobytes()
        w.write_message("/camera/labels", comp, {"header": hdr, "format": fmt, "data": mask},
                        log_time=1)
        w.finish()
    return p


def _png_header(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    idat = zlib.compress(b"\x00" * 4096)
    return (b"\x89PNG\r\n\x1a\n" + chunk + struct.pack(">I", len(idat)) + b"IDAT" + idat
            + struct.pack(">I", zlib.crc32(b"IDAT" + idat)))


def test_hostile_images_are_skipped_with_their_reason(tmp_path: Path, worker: Worker) -> None:
    cases = {
        "step-2^32": (dict(image={"height": 1, "width": 8, "encoding": "mono8",
                                  "step": 2**32 - 1, "data": b"\x01" * 8}),
                      "does not fit 8x1 mono8"),
        "png-32000": (dict(mask_png=_png_header(32000, 32000)),
                      "mask of 32000x32000 is above the limit of 64000000 pixels"),
        "png-60000": (dict(mask_png=_png_header(60000, 60000)), "above the limit"),
        "not-png": (dict(mask_png=b"BM" + b"\x00" * 64), "neither PNG nor JPEG"),
    }
    for name, (kw, reason) in cases.items():
        p = _ros2_log(tmp_path, name, **kw)
        res = _run(worker, "stats", str(p.parent.parent), "--no-cache", "--label-space",
                   "camvid11", "--json")
        assert res["code"] == 3 and "no labelled frames" in res["error"], (name, res)
        log = VehicleLog(p)
        list(log.frames())
        assert log.report.skipped == 1 and reason in " ".join(log.report.skip_reasons), (
            name, log.report.skip_reasons)


def test_json_raw_image_with_a_huge_step(tmp_path: Path, worker: Worker) -> None:
    p = tmp_path / "json" / "veh-1" / "drive.mcap"
    p.parent.mkdir(parents=True)
    with open(p, "wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("foxglove.RawImage", "jsonschema", b"{}")
        for topic in ("/camera/image", "/camera/labels"):
            cid = w.register_channel(topic, "json", sid)
            msg = {"timestamp": {"sec": 1, "nsec": 0}, "width": 8, "height": 1,
                   "encoding": "mono8", "step": 1e13, "data": "AQEBAQEBAQE="}
            w.add_message(cid, 1, json.dumps(msg).encode(), 1)
        w.finish()
    res = _run(worker, "inspect", str(p))
    assert res["code"] == 0
    log = VehicleLog(p)
    list(log.frames())
    assert log.report.skipped == 1 and "step 10000000000000" in " ".join(log.report.skip_reasons)


def test_jpeg_bytes_labelled_png_are_a_lossy_mask(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    jpeg = cv2.imencode(".jpg", np.ones((8, 8), np.uint8))[1].tobytes()
    p = _ros2_log(tmp_path, "jpeg-mask", mask_png=jpeg, fmt="png")
    assert main(["stats", str(p.parent.parent), "--no-cache", "--label-space", "camvid11"]) == 3
    assert "a mask is JPEG-compressed" in capsys.readouterr().err


def test_inspect_says_what_it_was_given(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert main(["inspect", str(tmp_path / "empty.mcap")]) == 3
    assert "is 0 bytes long" in capsys.readouterr().err
    assert main(["inspect", str(tmp_path)]) == 3
    assert "is a folder" in capsys.readouterr().err


def test_flat_vehicle_and_masks_outside_the_space_name_the_vehicle(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from fedrc_edge.vehicle_logs.writer import LabelledFrame, write_vehicle_log

    flat = [LabelledFrame(1_000 + i, np.full((8, 8, 3), 90, np.uint8),
                          np.ones((8, 8), np.uint8)) for i in range(3)]
    (tmp_path / "flat" / "veh-grey").mkdir(parents=True)
    write_vehicle_log(tmp_path / "flat" / "veh-grey" / "d.mcap", flat, None, "camvid11")
    assert main(["stats", str(tmp_path / "flat"), "--no-cache"]) == 3
    err = capsys.readouterr().err
    assert "vehicle 'veh-grey'" in err and "variance must be positive" in err
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    rng = np.random.default_rng(0)
    outside = [LabelledFrame(1_000 + i, rng.integers(0, 255, (8, 8, 3), dtype=np.uint8),
                             np.full((8, 8), 200, np.uint8)) for i in range(3)]
    (tmp_path / "out" / "veh-x").mkdir(parents=True)
    write_vehicle_log(tmp_path / "out" / "veh-x" / "d.mcap", outside, None, "camvid11")
    capsys.readouterr()
    assert main(["ingest", str(tmp_path / "out"), "--base", str(g0), "--edge-id", "e",
                 "--out", str(tmp_path / "e.fedrc"), "--local-steps", "1"]) == 3
    err = capsys.readouterr().err
    assert "vehicle 'veh-x': no mask pixel is inside label space 'camvid11'" in err


def test_symlinked_folders_are_followed_once(tmp_path: Path) -> None:
    from fedrc_edge.vehicle_logs.fleet import find_logs

    (tmp_path / "real" / "veh-1").mkdir(parents=True)
    (tmp_path / "real" / "veh-1" / "d.mcap").write_bytes(MAGIC)
    (tmp_path / "edge").mkdir()
    (tmp_path / "edge" / "veh-1").symlink_to(tmp_path / "real" / "veh-1")
    (tmp_path / "edge" / "again").symlink_to(tmp_path / "edge")  # a loop
    logs = find_logs([tmp_path / "edge"])
    assert [(str(lf.path.relative_to(tmp_path)), lf.folder_vehicle) for lf in logs] == [
        ("edge/veh-1/d.mcap", "veh-1")]


def test_edge_ids_cannot_forge_table_lines(tmp_path: Path, example_logs: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id",
                 "a\ncity-z  999", "--out", str(tmp_path / "e.fedrc")]) == 2
    assert "without control characters" in capsys.readouterr().err


def test_a_bogus_message_definition_is_damage(tmp_path: Path, worker: Worker,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A ROS 2 schema whose field definition the parser refuses: every frame on it is
    skipped and counted with the reason (inspect exit 0), and a vehicle left without
    labelled frames is one error line (stats exit 3), never an internal error."""
    from .fuzzing import _ros2_messages, schema_log

    image, mask = _ros2_messages()
    bogus = COMPRESSED_MSGDEF.replace("string format", "stringformat")
    p = schema_log(tmp_path / "bogus" / "veh-1" / "drive.mcap",
                   "sensor_msgs/msg/CompressedImage", "ros2msg", bogus.encode(), "cdr",
                   image, mask)
    log = VehicleLog(p)
    assert list(log.frames()) == []
    assert log.report.skipped == 2
    reasons = " ".join(log.report.skip_reasons)
    assert "cannot be parsed (InvalidFieldDefinition)" in reasons, reasons
    assert _run(worker, "inspect", str(p))["code"] == 0
    res = _run(worker, "stats", str(p.parent.parent), "--no-cache")
    assert res["code"] == 3 and "no labelled frames" in res["error"], res
    capsys.readouterr()
    assert main(["inspect", str(p)]) == 0
    assert capsys.readouterr().err == ""  # the parser's own complaint is not printed
