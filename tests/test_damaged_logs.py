"""Damaged logs: truncation at any byte, bad chunks, broken framing. Nothing crashes and
every loss is reported."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from fedrc_edge.cli import main
from fedrc_edge.vehicle_logs.reader import VehicleLog
from fedrc_edge.vehicle_logs.writer import LabelledFrame, write_vehicle_log

from .logs import frames

FR = frames(24, seed=5, h=16, w=20)


def _log(tmp_path: Path, compression: str, name: str = "d.mcap") -> Path:
    p = tmp_path / name
    write_vehicle_log(p, [LabelledFrame(s, i, m) for s, i, m in FR], "veh-1", "camvid11",
                      image_encoding="rgb8", chunk_size=3000, compression=compression)
    return p


def _record_ends(data: bytes) -> list[int]:
    """For each frame, the byte offset where both its messages have been written (raw data
    of uncompressed chunks sits in the file as is)."""
    ends = []
    for _, img, mask in FR:
        i = data.find(img.tobytes())
        m = data.find(mask.tobytes(), i)
        assert i > 0 and m > 0
        ends.append(m + mask.nbytes)
    return ends


def test_truncated_at_every_offset_yields_every_complete_pair(tmp_path: Path) -> None:
    full = _log(tmp_path, "none")
    data = full.read_bytes()
    ends = _record_ends(data)
    cut_file = tmp_path / "cut.mcap"
    step = max(1, len(data) // 300)
    checked = 0
    for cut in list(range(8, len(data), step)) + [e for e in ends]:
        cut_file.write_bytes(data[:cut])
        log = VehicleLog(cut_file)
        got = [f.stamp for f in log.frames()]
        expected = [s for (s, _, _), e in zip(FR, ends, strict=True) if e <= cut]
        assert got == expected, f"cut at {cut}"
        assert not log.report.complete
        assert log.report.damage, f"cut at {cut}: loss not reported"
        checked += 1
    assert checked > 250


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_truncated_compressed_log_yields_a_growing_prefix(tmp_path: Path,
                                                           compression: str) -> None:
    data = _log(tmp_path, compression).read_bytes()
    cut_file = tmp_path / "cut.mcap"
    previous: list[int] = []
    for cut in range(8, len(data), max(1, len(data) // 150)):
        cut_file.write_bytes(data[:cut])
        got = [f.stamp for f in VehicleLog(cut_file).frames()]
        assert got == [s for s, _, _ in FR[: len(got)]], f"cut at {cut}: not a prefix"
        assert len(got) >= len(previous), f"cut at {cut}: lost frames a shorter cut had"
        previous = got
    cut_file.write_bytes(data[: len(data) - 1])
    assert len(list(VehicleLog(cut_file).frames())) == len(FR)  # only the footer is gone


def _chunks(path: Path) -> list[tuple[int, int, int, int]]:
    """(start offset, length, message count, first frame index) of each chunk."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    out = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        out.append((ci.chunk_start_offset, ci.chunk_length, ci.message_start_time,
                    ci.message_end_time))
    return out


def test_bad_crc_costs_only_that_chunk(tmp_path: Path) -> None:
    p = _log(tmp_path, "zstd")
    chunks = _chunks(p)
    assert len(chunks) >= 4
    start, length, t0, t1 = chunks[len(chunks) // 2]
    data = bytearray(p.read_bytes())
    data[start + length - 20] ^= 0xFF  # inside the compressed records
    p.write_bytes(bytes(data))
    log = VehicleLog(p)
    got = {f.stamp for f in log.frames()}
    lost = {s for s, _, _ in FR} - got
    assert lost and all(t0 <= s <= t1 for s in lost)
    assert log.report.chunks_lost == 1
    assert any("chunk lost" in str(d["what"]) for d in log.report.damage)


def test_broken_framing_resumes_at_the_next_indexed_chunk(tmp_path: Path) -> None:
    p = _log(tmp_path, "zstd")
    chunks = _chunks(p)
    start, _, t0, t1 = chunks[1]
    data = bytearray(p.read_bytes())
    data[start + 1: start + 9] = struct.pack("<Q", 2**50)  # garbage record length
    p.write_bytes(bytes(data))
    log = VehicleLog(p)
    got = {f.stamp for f in log.frames()}
    lost = {s for s, _, _ in FR} - got
    assert lost and all(t0 <= s <= t1 for s in lost)
    assert any("resuming at the next indexed chunk" in str(d["what"])
               for d in log.report.damage)


def test_garbage_bytes_never_crash(tmp_path: Path) -> None:
    p = _log(tmp_path, "zstd")
    data = p.read_bytes()
    rng = np.random.default_rng(0)
    bad = tmp_path / "bad.mcap"
    for _ in range(60):
        buf = bytearray(data)
        for pos in rng.integers(8, len(buf), 5):
            buf[int(pos)] = int(rng.integers(0, 256))
        bad.write_bytes(bytes(buf))
        log = VehicleLog(bad)
        got = list(log.frames())
        assert len(got) <= len(FR)


def test_stats_reports_losses_per_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    v = tmp_path / "logs" / "veh-1"
    v.mkdir(parents=True)
    data = _log(tmp_path, "zstd").read_bytes()
    (v / "cut.mcap").write_bytes(data[: len(data) // 2])
    (v / "whole.mcap").write_bytes(data)
    assert main(["stats", str(tmp_path / "logs"), "--json"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    files = {Path(f["path"]).name: f for f in doc["vehicles"][0]["files"]}
    assert files["cut.mcap"]["damage"] and not files["cut.mcap"]["complete"]
    assert files["whole.mcap"]["damage"] == [] and files["whole.mcap"]["frames"] == len(FR)
    assert main(["stats", str(tmp_path / "logs")]) == 0
    human = capsys.readouterr().out
    assert "damage: " in human and "cut.mcap" in human


def test_no_labelled_frames_is_an_input_error(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    v = tmp_path / "veh"
    v.mkdir()
    write_vehicle_log(v / "d.mcap", [LabelledFrame(s, i, None) for s, i, _ in FR[:3]])
    assert main(["stats", str(tmp_path)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: vehicle 'veh' has no labelled frames")


def test_inspect_shows_vehicle_topics_pairs_range_and_damage(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    data = _log(tmp_path, "zstd").read_bytes()
    cut = tmp_path / "veh-x" / "cut.mcap"
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["inspect", str(cut), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["vehicle_id"] == "veh-1" and doc["vehicle_id_from"] == "metadata"
    assert doc["topics"]["/camera/image"]["type"] == "sensor_msgs/msg/Image"
    assert 0 < doc["pairs"] < len(FR) and not doc["complete"] and doc["damage"]
    assert doc["first_stamp"] == FR[0][0] and doc["last_stamp"] == FR[doc["pairs"] - 1][0]
    assert main(["inspect", str(cut)]) == 0
    human = capsys.readouterr().out
    assert "INCOMPLETE" in human and "damage at byte" in human and "/camera/labels" in human
