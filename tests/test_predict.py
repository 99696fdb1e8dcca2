"""`fedrc predict` writes an MCAP that Foxglove opens: read back here with the mcap library
and the Foxglove protobuf schemas (not our reader), frame by frame against the inputs."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import load_state_dict
from fedrc_edge.maths.labels import PALETTES
from fedrc_edge.models import build_model
from fedrc_edge.vehicle_logs.writer import LabelledFrame, write_vehicle_log

from .helpers import trained_global

MEAN, STD = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])


def _inputs(log: Path) -> dict[int, dict[str, np.ndarray]]:
    """Input images and masks by stamp, decoded with mcap-ros2-support and OpenCV."""
    out: dict[int, dict[str, np.ndarray]] = {}
    with open(log, "rb") as fh:
        for _, channel, _message, ros in make_reader(
                fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            stamp = ros.header.stamp.sec * 10**9 + ros.header.stamp.nanosec
            data = np.frombuffer(bytes(ros.data), np.uint8)
            key = "image" if channel.topic == "/camera/image" else "mask"
            if hasattr(ros, "encoding"):  # sensor_msgs/Image: rgb8 or mono8 rows
                arr = data.reshape(ros.height, ros.step)[:, : ros.width * (
                    3 if ros.encoding == "rgb8" else 1)].reshape(ros.height, ros.width, -1)
                arr = arr.squeeze(2) if arr.shape[2] == 1 else arr
            else:  # CompressedImage: OpenCV decodes to BGR
                arr = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
                arr = arr[:, :, ::-1] if arr.ndim == 3 else arr
            out.setdefault(stamp, {})[key] = arr
    return out


def _expected_logits(ckpt: Path, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The model's logits at the image's resolution, computed here (classes x H x W)."""
    model = build_model("deeplabv3plus-tiny", 11).eval()
    model.load_state_dict(load_state_dict(ckpt))
    x = cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_LINEAR) / 255.0
    t = torch.from_numpy(((x - MEAN) / STD).transpose(2, 0, 1)[None].astype(np.float32))
    with torch.no_grad():
        up = F.interpolate(model(t), size=image.shape[:2], mode="bilinear",
                           align_corners=False)
    return up[0].numpy()


def _is_an_argmax(pred: np.ndarray, logits: np.ndarray, tol: float = 1e-4) -> bool:
    """Every pixel's class has the largest logit, up to float rounding: the command
    normalises in float32 where this file does in float64, so a pixel whose two best
    classes are within rounding (seen: 4.5e-8 apart) may go either way."""
    mine = np.take_along_axis(logits, pred[None].astype(np.int64), axis=0)[0]
    return bool(np.all(mine >= logits.max(axis=0) - tol))


def test_predictions_open_as_foxglove_images(tmp_path: Path, example_logs: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    g1 = trained_global(tmp_path, example_logs, "48x64", 3)
    src = next(example_logs.glob("test/city-a/*.mcap"))
    inputs = _inputs(src)
    # one more drive with an image that has no mask
    extra = tmp_path / "logs" / "veh-x" / "d.mcap"
    extra.parent.mkdir(parents=True)
    first = inputs[min(inputs)]["image"]
    write_vehicle_log(extra, [LabelledFrame(5, first, None)], "veh-x", "camvid11")
    out = tmp_path / "pred.mcap"
    capsys.readouterr()
    assert main(["predict", str(g1), str(src), str(extra), "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == len(inputs) + 1 and doc["labelled"] == len(inputs)

    got: dict[str, dict[int, object]] = {}
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name for s in summary.schemas.values()}
        assert "foxglove.RawImage" in schemas
        for schema, channel, message in reader.iter_messages():
            if schema is not None and schema.name == "foxglove.RawImage":
                value: object = RawImage.FromString(message.data)
            else:
                value = json.loads(message.data)
            assert message.log_time in (*inputs, 5)
            got.setdefault(channel.topic, {})[message.log_time] = value
    assert set(got["/camera/image"]) == {*inputs, 5}
    assert set(got["/fedrc/ground_truth"]) == set(inputs)  # no truth for the extra image
    assert 5 in got["/fedrc/prediction"] and 5 not in got["/fedrc/metrics"]
    colours = np.array(PALETTES["camvid11"], np.uint8)
    for stamp, frame in inputs.items():
        img, mask = frame["image"], frame["mask"]
        h, w = mask.shape

        def arr(topic: str, channels: int, stamp: int = stamp, h: int = h, w: int = w
                ) -> np.ndarray:
            msg = got[topic][stamp]
            assert isinstance(msg, RawImage)
            assert (msg.width, msg.height) == (w, h)
            assert msg.timestamp.ToNanoseconds() == stamp
            return np.frombuffer(msg.data, np.uint8).reshape(h, w, channels).squeeze()

        assert np.array_equal(arr("/camera/image", 3), img)
        pred = arr("/fedrc/prediction", 1)
        logits = _expected_logits(g1, img, (48, 64))
        assert _is_an_argmax(pred, logits)
        assert (pred != logits.argmax(axis=0)).mean() < 0.001
        overlay = (img * 0.5 + colours[pred] * 0.5).astype(np.uint8)
        assert np.abs(arr("/fedrc/overlay", 3).astype(int) - overlay).max() <= 1
        truth = np.where(mask < 11, mask, 255)
        assert np.array_equal(arr("/fedrc/ground_truth", 1), truth)
        err = arr("/fedrc/error", 3)
        assert np.array_equal(err[(truth == pred)], np.tile([0, 160, 0], ((truth == pred)
                                                                          .sum(), 1)))
        metrics = got["/fedrc/metrics"][stamp]
        assert isinstance(metrics, dict)
        valid = truth != 255
        # percent, as evaluate prints (formats/predictions.md)
        assert metrics["pixel_accuracy"] == pytest.approx(100 * (pred == truth)[valid].mean())
        ious = [100 * np.sum((pred == k) & (truth == k)) / np.sum(((pred == k) | (truth == k))
                                                                   & valid)
                for k in range(11) if np.any(((pred == k) | (truth == k)) & valid)]
        assert metrics["mIoU"] == pytest.approx(float(np.mean(ious)))
    with open(out, "rb") as fh:  # the checkpoint that made it, by the mcap reader
        records = list(make_reader(fh).iter_metadata())
    assert [r.name for r in records] == ["fedrc"]
    assert records[0].metadata["checkpoint_sha256"] == hashlib.sha256(g1.read_bytes()).hexdigest()


def test_masks_in_another_space_are_predicted_not_scored(
        tmp_path: Path, example_logs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A camvid11 model over logs labelled in Cityscapes ids: every image is predicted,
    none scored, and stderr says so (predict used to refuse such logs)."""
    g1 = trained_global(tmp_path, example_logs, "48x64", 1)
    src = next(example_logs.glob("test/city-a/*.mcap"))
    capsys.readouterr()
    out = tmp_path / "p.mcap"
    assert main(["predict", str(g1), str(src), "--label-space", "cityscapes-labelid",
                 "--out", str(out), "--json"]) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert doc["labelled"] == 0 and doc["unscored"] == doc["frames"] == len(_inputs(src))
    assert "predicted, not scored" in cap.err
    with open(out, "rb") as fh:
        topics = {c.topic for _, c, _ in make_reader(fh).iter_messages()}
    assert "/fedrc/prediction" in topics and "/fedrc/metrics" not in topics
