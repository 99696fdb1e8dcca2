"""Vehicle logs: our writer, independent writers, encodings, pairing, label spaces."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.writer import Writer as McapWriter

from fedrc_edge.cli import main
from fedrc_edge.errors import FedrcError
from fedrc_edge.maths.labels import CITYSCAPES_LABELID_TO_TRAINID, SPACES, label_space
from fedrc_edge.vehicle_logs import fleet, reader
from fedrc_edge.vehicle_logs.fleet import ReadOptions, fleet_stats
from fedrc_edge.vehicle_logs.reader import VehicleLog
from fedrc_edge.vehicle_logs.writer import LabelledFrame, write_vehicle_log

from .logs import expected_vehicle, frames


def _approx(g: object, e: object) -> None:
    assert g.n == e.n  # type: ignore[attr-defined]
    assert g.mean == pytest.approx(e.mean, rel=1e-12)  # type: ignore[attr-defined]
    assert g.var == pytest.approx(e.var, rel=1e-12)  # type: ignore[attr-defined]


@pytest.mark.parametrize("encoding", ["png", "rgb8", "bgr8", "jpeg"])
def test_own_writer_roundtrip(tmp_path: Path, encoding: str) -> None:
    fr = frames(6)
    p = tmp_path / "veh" / "d.mcap"
    p.parent.mkdir()
    write_vehicle_log(p, [LabelledFrame(s, i, m) for s, i, m in fr], "veh-9", "camvid11",
                      image_encoding=encoding, chunk_size=4096)
    log = VehicleLog(p)
    got = list(log.frames())
    assert [f.stamp for f in got] == [s for s, _, _ in fr]
    for f, (_, img, mask) in zip(got, fr, strict=True):
        assert np.array_equal(f.mask, mask)
        if encoding != "jpeg":
            assert np.array_equal(f.image, img)
    assert log.report.vehicle_id == "veh-9" and log.report.label_space == "camvid11"
    assert log.report.complete and log.report.chunks > 1


def test_unlabeled_and_orphans_are_counted(tmp_path: Path) -> None:
    fr = frames(5)
    lf = [LabelledFrame(s, i, m if k % 2 == 0 else None) for k, (s, i, m) in enumerate(fr)]
    lf.append(LabelledFrame(42, None, fr[0][2]))  # a mask without its image
    p = tmp_path / "d.mcap"
    write_vehicle_log(p, lf)
    log = VehicleLog(p)
    assert len(list(log.frames())) == 3
    assert (log.report.unlabeled, log.report.orphan_masks) == (2, 1)


def test_undecodable_frame_is_skipped_and_counted(tmp_path: Path) -> None:
    fr = frames(4)
    lf = [LabelledFrame(s, i, m) for s, i, m in fr]
    lf[1] = LabelledFrame(fr[1][0], None, fr[1][2], image_bytes=b"\x89PNG garbage")
    p = tmp_path / "d.mcap"
    write_vehicle_log(p, lf)
    log = VehicleLog(p)
    assert len(list(log.frames())) == 3
    assert log.report.skipped == 1


def test_jpeg_mask_is_refused(tmp_path: Path) -> None:
    _, img, mask = frames(1)[0]
    ok, jpg = cv2.imencode(".jpg", mask)
    assert ok
    with open(tmp_path / "j.mcap", "wb") as fh:
        w = McapWriter(fh)
        w.start()
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        ci = w.register_channel("/camera/image", "json", sid)
        cm = w.register_channel("/camera/labels", "json", sid)
        for ch, fmt, data in ((ci, "png", cv2.imencode(".png", img)[1].tobytes()),
                              (cm, "jpeg", jpg.tobytes())):
            msg = {"timestamp": {"sec": 1, "nsec": 0}, "format": fmt,
                   "data": base64.b64encode(data).decode()}
            w.add_message(ch, 1, json.dumps(msg).encode(), 1)
        w.finish()
    with pytest.raises(FedrcError, match="JPEG"):
        list(VehicleLog(tmp_path / "j.mcap").frames())


def test_foxglove_json_raw_images(tmp_path: Path) -> None:
    fr = frames(3)
    p = tmp_path / "v1" / "fox.mcap"
    p.parent.mkdir()
    with open(p, "wb") as fh:
        w = McapWriter(fh)
        w.start()
        sid = w.register_schema("foxglove.RawImage", "jsonschema", b"{}")
        ci = w.register_channel("/camera/image", "json", sid)
        cm = w.register_channel("/camera/labels", "json", sid)
        for stamp, img, mask in fr:
            for ch, enc, arr in ((ci, "bgra8", np.dstack([img[:, :, ::-1],
                                                          np.full(img.shape[:2], 9, np.uint8)])),
                                 (cm, "mono8", mask)):
                chans = 1 if arr.ndim == 2 else arr.shape[2]
                msg = {"timestamp": {"sec": stamp // 10**9, "nsec": stamp % 10**9},
                       "frame_id": "cam", "width": arr.shape[1], "height": arr.shape[0],
                       "encoding": enc, "step": arr.shape[1] * chans,
                       "data": base64.b64encode(np.ascontiguousarray(arr).tobytes()).decode()}
                w.add_message(ch, stamp, json.dumps(msg).encode(), stamp)
        w.finish()
    fs = fleet_stats([tmp_path], ReadOptions(label_space="camvid11"))
    _approx(fs.vehicles[0].gaussian, expected_vehicle([i for _, i, _ in fr]))


def test_mcap_ros2_support_writer_bgra_and_png_masks(tmp_path: Path) -> None:
    from mcap_ros2.writer import Writer as Ros2Writer

    from fedrc_edge.vehicle_logs.writer import COMPRESSED_MSGDEF, IMAGE_MSGDEF

    fr = frames(4, seed=3)
    p = tmp_path / "veh-r" / "r.mcap"
    p.parent.mkdir()
    with open(p, "wb") as fh:
        w = Ros2Writer(fh)
        raw = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        comp = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_MSGDEF)
        for stamp, img, mask in fr:
            hdr = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "c"}
            bgra = np.dstack([img[:, :, ::-1], np.zeros(img.shape[:2], np.uint8)])
            pad = 8  # row padding: step > width * 4
            rows = np.zeros((img.shape[0], img.shape[1] * 4 + pad), np.uint8)
            rows[:, : img.shape[1] * 4] = bgra.reshape(img.shape[0], -1)
            w.write_message("/camera/image", raw, {
                "header": hdr, "height": img.shape[0], "width": img.shape[1],
                "encoding": "bgra8", "is_bigendian": 0, "step": img.shape[1] * 4 + pad,
                "data": rows.tobytes()}, log_time=stamp)
            w.write_message("/camera/labels", comp, {
                "header": hdr, "format": "png",
                "data": cv2.imencode(".png", mask)[1].tobytes()}, log_time=stamp)
        w.finish()
    got = list(VehicleLog(p).frames())
    assert all(np.array_equal(f.image, i) for f, (_, i, _) in zip(got, fr, strict=True))
    fs = fleet_stats([tmp_path], ReadOptions(label_space="camvid11"))
    _approx(fs.vehicles[0].gaussian, expected_vehicle([i for _, i, _ in fr]))


def test_rosbags_rosbag2_mcap_folder(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    fr = frames(5, seed=7)
    bag = tmp_path / "intake" / "veh-007" / "drive_01"
    bag.parent.mkdir(parents=True)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ci = w.add_connection("/camera/image", Image.__msgtype__, typestore=ts)
        cm = w.add_connection("/camera/labels", Image.__msgtype__, typestore=ts)
        for stamp, img, mask in fr:
            hdr = Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="c")
            mi = Image(header=hdr, height=img.shape[0], width=img.shape[1], encoding="rgb8",
                       is_bigendian=0, step=img.shape[1] * 3, data=img.reshape(-1))
            mm = Image(header=hdr, height=mask.shape[0], width=mask.shape[1], encoding="mono8",
                       is_bigendian=0, step=mask.shape[1], data=mask.reshape(-1))
            w.write(ci, stamp, ts.serialize_cdr(mi, Image.__msgtype__))
            w.write(cm, stamp, ts.serialize_cdr(mm, Image.__msgtype__))
    assert (bag / "metadata.yaml").is_file()
    fs = fleet_stats([tmp_path / "intake"], ReadOptions(label_space="camvid11"))
    assert [v.id for v in fs.vehicles] == ["veh-007"]  # first folder under the ingested one
    _approx(fs.vehicles[0].gaussian, expected_vehicle([i for _, i, _ in fr]))


def test_foxglove_sdk_writer(tmp_path: Path) -> None:
    import foxglove
    from foxglove.channels import CompressedImageChannel, RawImageChannel
    from foxglove.messages import CompressedImage, RawImage, Timestamp

    fr = frames(4, seed=11)
    p = tmp_path / "veh-f" / "sdk.mcap"
    p.parent.mkdir()
    with foxglove.open_mcap(p):
        ci = CompressedImageChannel("/camera/image")
        cm = RawImageChannel("/camera/labels")
        for stamp, img, mask in fr:
            t = Timestamp(sec=stamp // 10**9, nsec=stamp % 10**9)
            ci.log(CompressedImage(timestamp=t, frame_id="c", format="png",
                                   data=cv2.imencode(".png", img[:, :, ::-1])[1].tobytes()),
                   log_time=stamp)
            cm.log(RawImage(timestamp=t, frame_id="c", width=mask.shape[1],
                            height=mask.shape[0], encoding="mono8", step=mask.shape[1],
                            data=mask.tobytes()), log_time=stamp)
    got = list(VehicleLog(p).frames())
    assert len(got) == 4
    assert all(np.array_equal(f.image, i) and np.array_equal(f.mask, m)
               for f, (_, i, m) in zip(got, fr, strict=True))
    fs = fleet_stats([tmp_path], ReadOptions(label_space="camvid11"))
    _approx(fs.vehicles[0].gaussian, expected_vehicle([i for _, i, _ in fr]))


def test_cityscapes_table_matches_cityscapesscripts() -> None:
    from cityscapesscripts.helpers.labels import labels

    for lab in labels:
        if 0 <= lab.id <= 33:
            expected = 255 if lab.trainId in (255, -1) else lab.trainId
            assert CITYSCAPES_LABELID_TO_TRAINID[lab.id] == expected, lab.name
    space = label_space("cityscapes-labelid")
    assert space.num_classes == 19
    mapped, outside = space.map(np.array([[7, 26, 0, 200]], np.uint8))
    assert mapped.tolist() == [[0, 13, 255, 255]] and outside == 1


def test_label_spaces() -> None:
    cam = SPACES["camvid11"]
    mapped, outside = cam.map(np.array([[0, 10, 11, 12]], np.uint8))
    assert mapped.tolist() == [[0, 10, 255, 255]] and outside == 1
    carla = SPACES["carla"]
    assert carla.red_channel and carla.target == "cityscapes-trainid"
    assert carla.lut[[1, 7, 14, 24, 0, 22]].tolist() == [0, 6, 13, 0, 255, 255]
    tid = SPACES["cityscapes-trainid"]
    assert tid.map(np.array([[18, 255, 19]], np.uint8))[1] == 1


def test_carla_red_channel_masks(tmp_path: Path) -> None:
    _, img, _ = frames(1)[0]
    tags = np.random.default_rng(0).integers(0, 29, img.shape[:2], dtype=np.uint8)
    raw = np.dstack([np.zeros_like(tags), np.full_like(tags, 77), tags])  # BGR: tag in red
    p = tmp_path / "c.mcap"
    write_vehicle_log(p, [LabelledFrame(1, img, mask_bytes=cv2.imencode(".png", raw)[1]
                                        .tobytes())], label_space="carla")
    fs = fleet.compute_file_stats(p, ReadOptions())
    hist = np.bincount(SPACES["carla"].lut[tags].reshape(-1), minlength=256)[:19]
    assert fs.class_pixels(SPACES["carla"]) == hist.tolist()


def test_outside_label_values_are_reported(tmp_path: Path) -> None:
    fr = frames(2, classes=14)  # camvid11 has ids 0..11
    p = tmp_path / "v" / "d.mcap"
    p.parent.mkdir()
    write_vehicle_log(p, [LabelledFrame(s, i, m) for s, i, m in fr], label_space="camvid11")
    fs = fleet_stats([tmp_path], ReadOptions())
    rec = fleet.file_record(fs.files[0])
    assert rec["outside_labels"] == int(sum((m >= 12).sum() for _, _, m in fr)) > 0


def test_stats_cache_decodes_only_new_logs(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    real = reader.decode_image

    def counting(msg: object, *args: object) -> np.ndarray:
        calls["n"] += 1
        return real(msg, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(reader, "decode_image", counting)
    logs = tmp_path / "logs"
    for v in ("a", "b"):
        (logs / v).mkdir(parents=True)
        fr = frames(3, seed=ord(v))
        write_vehicle_log(logs / v / "d1.mcap", [LabelledFrame(s, i, m) for s, i, m in fr],
                          label_space="camvid11")
    opts = ReadOptions(cache_dir=tmp_path / "cache")
    first = fleet_stats([logs], opts).to_json()
    assert calls["n"] == 6
    again = fleet_stats([logs], opts).to_json()
    assert calls["n"] == 6 and again == first
    fr = frames(2, seed=99)
    write_vehicle_log(logs / "a" / "d2.mcap", [LabelledFrame(s, i, m) for s, i, m in fr],
                      label_space="camvid11")
    third = fleet_stats([logs], opts)
    assert calls["n"] == 8  # only the new log was decoded
    assert third.vehicles[0].gaussian.n == 5


def test_workers_give_identical_results(tmp_path: Path) -> None:
    for v in ("a", "b", "c"):
        (tmp_path / v).mkdir()
        fr = frames(3, seed=ord(v))
        write_vehicle_log(tmp_path / v / "d.mcap", [LabelledFrame(s, i, m) for s, i, m in fr],
                          label_space="camvid11")
    one = fleet_stats([tmp_path], ReadOptions(workers=1)).to_json()
    two = fleet_stats([tmp_path], ReadOptions(workers=2)).to_json()
    assert one == two


def test_fedrc_metadata_names_the_vehicle(tmp_path: Path) -> None:
    for folder, vid in (("x", "veh-1"), ("y", "veh-1"), ("z", None)):
        (tmp_path / folder).mkdir()
        fr = frames(2, seed=ord(folder))  # distinct drives: identical files are refused
        write_vehicle_log(tmp_path / folder / "d.mcap",
                          [LabelledFrame(s, i, m) for s, i, m in fr], vid, "camvid11")
    fs = fleet_stats([tmp_path], ReadOptions())
    assert [(v.id, v.gaussian.n) for v in fs.vehicles] == [("veh-1", 4), ("z", 2)]


def test_camvid_frames_as_a_vehicle_log(tmp_path: Path, camvid: Path) -> None:
    names = sorted((camvid / "train").glob("0001TP_*.png"))[:6]
    lf = [LabelledFrame(i * 10**8, image_bytes=p.read_bytes(),
                        mask_bytes=(camvid / "trainannot" / p.name).read_bytes())
          for i, p in enumerate(names)]
    (tmp_path / "veh").mkdir()
    write_vehicle_log(tmp_path / "veh" / "d.mcap", lf, label_space="camvid11")
    fs = fleet_stats([tmp_path], ReadOptions())
    imgs = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in names]
    _approx(fs.vehicles[0].gaussian, expected_vehicle(imgs))
    assert fleet.file_record(fs.files[0])["outside_labels"] == 0


def test_pairing_window_is_bounded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Unmatched messages wait in a bounded window; those pushed out are counted, not kept."""
    monkeypatch.setattr(reader, "MAX_PENDING", 4)
    fr = frames(10)
    images = [LabelledFrame(s, i, None) for s, i, _ in fr]
    masks = [LabelledFrame(s, None, m) for s, _, m in fr]
    p = tmp_path / "d.mcap"
    write_vehicle_log(p, images + masks)  # every mask arrives after all ten images
    log = VehicleLog(p)
    got = [f.stamp for f in log.frames()]
    assert got == [s for s, _, _ in fr[6:]]  # only the last four images were still waiting
    assert log.report.unlabeled == 6 and log.report.orphan_masks == 6


def test_a_vehicle_with_and_without_metadata_is_read_in_its_one_space(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One drive carries the fedrc record (camvid11), the other is a plain bag without it:
    both count in camvid11 (once an internal error from per-file class histograms)."""
    fr = frames(6, seed=3, classes=13)  # 11 is camvid11's void; 12 is outside the space
    (tmp_path / "edge" / "veh-1").mkdir(parents=True)
    write_vehicle_log(tmp_path / "edge" / "veh-1" / "a.mcap",
                      [LabelledFrame(s, i, m) for s, i, m in fr[:3]], "veh-1", "camvid11")
    write_vehicle_log(tmp_path / "edge" / "veh-1" / "b.mcap",
                      [LabelledFrame(s, i, m) for s, i, m in fr[3:]])  # no metadata at all
    fs = fleet.fleet_stats([tmp_path / "edge"], ReadOptions())
    (v,) = fs.vehicles
    masks = np.stack([m for _, _, m in fr])
    assert v.class_pixels() == np.bincount(masks[masks < 11], minlength=11).tolist()
    assert [f.report["outside_labels"] for f in v.files] == [
        int((np.stack([m for _, _, m in part]) == 12).sum()) for part in (fr[:3], fr[3:])]
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--strategy", "fedir", "--input-size", "32x32", "--out", str(g0)]) == 0
    assert main(["ingest", str(tmp_path / "edge"), "--base", str(g0), "--edge-id", "e",
                 "--local-steps", "1", "--out", str(tmp_path / "e.fedrc")]) == 0


def test_decoding_threads_change_nothing(example_logs: Path) -> None:
    """The same statistics and the same training samples, in the same order, whether a log
    decodes on one thread or on a pool of three."""
    from fedrc_edge.edge.frames import VehicleFrames
    from fedrc_edge.maths.labels import SPACES

    one = fleet_stats([example_logs / "city-b"], ReadOptions(decode_threads=1)).to_json()
    three = fleet_stats([example_logs / "city-b"], ReadOptions(decode_threads=3)).to_json()
    assert one == three
    files = sorted((example_logs / "city-b").rglob("*.mcap"))
    a, b = (list(VehicleFrames(files, SPACES["camvid11"], (16, 24), decode_threads=n).stream())
            for n in (1, 3))
    assert len(a) == len(b) == 20
    assert all(np.array_equal(x.image, y.image) and np.array_equal(x.mask, y.mask)
               for x, y in zip(a, b, strict=True))
