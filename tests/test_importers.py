"""`fedrc import` on small folders in each dataset's released layout, and on real CamVid."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fedrc_edge.cli import main
from fedrc_edge.errors import FedrcError
from fedrc_edge.importers.camvid import import_camvid
from fedrc_edge.importers.carla import import_carla
from fedrc_edge.importers.cityscapes import import_cityscapes
from fedrc_edge.vehicle_logs.fleet import find_logs
from fedrc_edge.vehicle_logs.reader import VehicleLog
from fedrc_edge.vehicle_logs.records import peek_metadata


def _png(path: Path, arr: np.ndarray) -> bytes:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), arr)
    return path.read_bytes()


def _rng_img(rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)


def _all_image_bytes(out: Path) -> list[bytes]:
    """Image payloads as stored in the logs (undecoded)."""
    got = []
    for lf in find_logs([out]):
        log = VehicleLog(lf.path)
        got += [m.data for kind, m in log.messages() if kind == "image"]
    return got


def _fake_camvid(root: Path) -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    originals = {}
    layout = {"train": [("0001TP", 8), ("0006R0", 6)], "val": [("0016E5", 5)],
              "test": [("Seq05VD", 7), ("0001TP", 4)]}
    for split, seqs in layout.items():
        for seq, n in seqs:
            for i in range(n):
                name = f"{seq}_{split}{i:05d}.png"
                originals[name] = _png(root / split / name, _rng_img(rng))
                _png(root / f"{split}annot" / name, rng.integers(0, 12, (12, 16), np.uint8))
    return originals


def test_camvid_layout_default_partition(tmp_path: Path) -> None:
    originals = _fake_camvid(tmp_path / "camvid")
    with pytest.raises(FedrcError, match="does not fit 30 frames"):  # the default 101 test frames
        import_camvid(tmp_path / "camvid", tmp_path / "out", partition=None)
    part = tmp_path / "p.toml"
    part.write_text("vehicles_per_edge = 2\ntest_frames = 5\n")
    doc = import_camvid(tmp_path / "camvid", tmp_path / "out2", part)
    assert set(doc["edges"]) == {"camvid-0001TP", "camvid-0006R0", "camvid-0016E5",
                                 "camvid-Seq05VD"}
    assert all(len(v) == 2 for v in doc["edges"].values())
    assert sum(doc["test"].values()) == 5
    stored = _all_image_bytes(tmp_path / "out2")
    assert sorted(stored) == sorted(originals.values())  # every frame once, bytes unchanged
    meta = peek_metadata(tmp_path / "out2" / "camvid-0001TP" / "0001TP-v1" / "drive-01.mcap")
    assert meta == {"vehicle_id": "0001TP-v1", "label_space": "camvid11"}


def test_explicit_partition_must_place_every_frame_once(tmp_path: Path) -> None:
    _fake_camvid(tmp_path / "camvid")
    part = tmp_path / "p.toml"
    part.write_text('[vehicles.only]\nedge = "e"\nframes = ["0001TP_train00000"]\n')
    with pytest.raises(FedrcError, match="every frame exactly once"):
        import_camvid(tmp_path / "camvid", tmp_path / "out", part)


def test_cityscapes_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    src = tmp_path / "cs"
    for split, cities in (("train", ["aachen", "bremen", "zurich", "newcity"]),
                          ("val", ["frankfurt"])):
        for city in cities:
            for i in range(2):
                stem = f"{city}_000000_{i:06d}"
                _png(src / "leftImg8bit" / split / city / f"{stem}_leftImg8bit.png",
                     _rng_img(rng))
                _png(src / "gtFine" / split / city / f"{stem}_gtFine_labelIds.png",
                     rng.integers(0, 34, (12, 16), np.uint8))
    doc = import_cityscapes(src, tmp_path / "out")
    assert doc["edges"] == {"cityscapes-west": {"aachen": 2}, "cityscapes-north": {"bremen": 2},
                            "cityscapes-south": {"zurich": 2},
                            "cityscapes-newcity": {"newcity": 2}}
    assert doc["test"] == {"frankfurt": 2}
    meta = peek_metadata(tmp_path / "out" / "cityscapes-west" / "aachen" / "drive-01.mcap")
    assert meta["label_space"] == "cityscapes-labelid"


def test_carla_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    src = tmp_path / "carla"
    for town in ("Town01", "Town02"):
        for ep in ("ep0", "ep1"):
            for i in range(10):
                _png(src / town / ep / "rgb" / f"{i:04d}.png", _rng_img(rng))
                tag = rng.integers(0, 29, (12, 16), np.uint8)
                _png(src / town / ep / "semantic" / f"{i:04d}.png",
                     np.dstack([np.zeros_like(tag), np.zeros_like(tag), tag]))
    doc = import_carla(src, tmp_path / "out")
    assert set(doc["edges"]) == {"carla-Town01", "carla-Town02"}
    assert doc["test"] == {"Town01": 2, "Town02": 2}
    assert sum(n for e in doc["edges"].values() for n in e.values()) == 36


def test_import_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _fake_camvid(tmp_path / "camvid")
    part = tmp_path / "p.toml"
    part.write_text("test_frames = 5\n")
    assert main(["import", "camvid", str(tmp_path / "camvid"), "--out", str(tmp_path / "o"),
                 "--partition", str(part), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 30
    assert main(["import", "camvid", str(tmp_path / "camvid"), "--out", str(tmp_path / "o"),
                 "--partition", str(part)]) == 3  # logs exist: never overwritten
    assert main(["import", "kitti", str(tmp_path), "--out", str(tmp_path / "k")]) == 2


def test_real_camvid_every_frame_exactly_once(tmp_path: Path, camvid: Path) -> None:
    doc = import_camvid(camvid, tmp_path / "out")
    assert doc["frames"] == 701
    assert sum(doc["test"].values()) == 101
    assert sum(n for e in doc["edges"].values() for n in e.values()) == 600
    assert set(doc["edges"]) == {"camvid-0001TP", "camvid-0006R0", "camvid-0016E5",
                                 "camvid-Seq05VD"}
    originals = sorted(p.read_bytes() for split in ("train", "val", "test")
                       for p in (camvid / split).glob("*.png"))
    assert sorted(_all_image_bytes(tmp_path / "out")) == originals


def test_a_validation_split_is_held_out_of_the_training_frames(tmp_path: Path) -> None:
    """Fake CamVid, 30 frames over four sequences (12, 6, 5, 7): 5 test frames as without
    a split, then --val-frames 6 from the 25 left, stratified by largest remainder over the
    sequences' remaining 10, 5, 4 and 6 frames (quotas 2.4, 1.2, 0.96, 1.44: 2, 1, 1, 2),
    one folder a sequence under val/; every frame stored once."""
    originals = _fake_camvid(tmp_path / "camvid")
    part = tmp_path / "p.toml"
    part.write_text("vehicles_per_edge = 2\ntest_frames = 5\n")
    plain = import_camvid(tmp_path / "camvid", tmp_path / "plain", part)
    assert main(["import", "camvid", str(tmp_path / "camvid"), "--out", str(tmp_path / "v"),
                 "--partition", str(part), "--val-frames", "6"]) == 0
    tests = {p.parent.name: p.read_bytes() for p in (tmp_path / "v" / "test").rglob("*.mcap")}
    assert tests == {p.parent.name: p.read_bytes()
                     for p in (tmp_path / "plain" / "test").rglob("*.mcap")}
    assert plain["test"] == {"0001TP": 2, "0006R0": 1, "0016E5": 1, "Seq05VD": 1}
    val = {d.name: sum(1 for _ in VehicleLog(d / "drive-01.mcap").frames())
           for d in sorted((tmp_path / "v" / "val").iterdir())}
    assert val == {"0001TP": 2, "0006R0": 1, "0016E5": 1, "Seq05VD": 2}
    assert sorted(_all_image_bytes(tmp_path / "v")) == sorted(originals.values())
    assert main(["import", "cityscapes", str(tmp_path / "camvid"), "--out",
                 str(tmp_path / "c"), "--val-frames", "3"]) == 2


def test_real_camvid_with_a_validation_split(tmp_path: Path, camvid: Path) -> None:
    """--val-frames 100 on real CamVid: the same 101 test frames, 100 validation frames
    from the 600 training frames, each sequence's share within one frame of its
    proportion, and 500 frames left to train on."""
    plain = import_camvid(camvid, tmp_path / "plain")
    doc = import_camvid(camvid, tmp_path / "out", val_frames=100)
    assert doc["test"] == plain["test"] and sum(doc["val"].values()) == 100
    train = {e[len("camvid-"):]: sum(v.values()) for e, v in plain["edges"].items()}
    for seq, n in doc["val"].items():
        assert abs(n - 100 * train[seq] / 600) < 1
    assert sum(n for e in doc["edges"].values() for n in e.values()) == 500
