"""`fedrc predict`: a checkpoint's predictions over vehicle logs, as an MCAP file that
Foxglove opens as is (formats/predictions.md).

Every frame keeps its input's timestamp: the camera image, the predicted class ids, a
colour overlay in the label space's palette, and where a mask exists the ground truth, an
error image and the frame's metrics. Images without a mask are predicted too.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from ..edge.frames import Sample, to_tensors
from ..errors import FedrcError
from ..files import storage
from ..files.atomic import AtomicFile
from ..files.guards import check_output
from ..formats.signing import Roster
from ..maths.labels import IGNORE, SPACES, label_space, palette
from ..maths.resizing import resize_image
from ..models.device import pick_device
from ..models.from_checkpoint import load_checkpoint_model
from ..vehicle_logs.fleet import find_logs
from ..vehicle_logs.images import ImageMessage, decode_image
from ..vehicle_logs.limits import DEFAULT_LIMITS, DecodeLimits
from ..vehicle_logs.reader import DEFAULT_TOPICS, Topics, VehicleLog
from ..vehicle_logs.records import peek_metadata

TOPICS = {"image": "/camera/image", "prediction": "/fedrc/prediction",
          "overlay": "/fedrc/overlay", "ground_truth": "/fedrc/ground_truth",
          "error": "/fedrc/error", "metrics": "/fedrc/metrics"}
METRICS_SCHEMA = {
    "title": "fedrc.FrameMetrics", "type": "object",
    "properties": {"timestamp": {"type": "object"}, "log": {"type": "string"},
                   "pixel_accuracy": {"type": "number", "description": "percent"},
                   "mIoU": {"type": "number", "description": "percent, as evaluate prints"},
                   "IoU": {"type": "object", "description": "class -> percent"}}}
OVERLAY_ALPHA = 0.5
ERROR_COLOURS = np.array([[0, 160, 0], [230, 0, 0], [0, 0, 0]], dtype=np.uint8)  # ok/wrong/void


@dataclass(frozen=True)
class PredictOptions:
    """How `predict` reads the logs and where it runs the model."""

    label_space: str | None = None
    device: str = "auto"
    topics: Topics = DEFAULT_TOPICS
    limits: DecodeLimits = DEFAULT_LIMITS
    force: bool = False
    roster: Roster | None = None  # the checkpoint's signer must be registered for its id


@dataclass
class PredictSummary:
    """What was written."""

    path: str
    frames: int = 0
    labelled: int = 0
    unscored: int = 0  # labelled frames whose masks' space the model does not predict
    topics: dict[str, str] = field(default_factory=lambda: dict(TOPICS))

    def to_json(self) -> dict[str, object]:
        return dict(self.__dict__)


class _Out:
    """The MCAP writer with the channels of a prediction file."""

    def __init__(self, stream: AtomicFile, source: dict[str, str]) -> None:
        self.w = Writer(stream, compression=CompressionType.ZSTD)  # type: ignore[arg-type]
        self.w.start(profile="", library="fedrc-edge")
        self.w.add_metadata("fedrc", source)  # which checkpoint made these predictions
        raw = self.w.register_schema(RawImage.DESCRIPTOR.full_name, "protobuf",
                                     build_file_descriptor_set(RawImage).SerializeToString())
        meta = self.w.register_schema("fedrc.FrameMetrics", "jsonschema",
                                      json.dumps(METRICS_SCHEMA).encode())
        self.ch = {k: self.w.register_channel(t, "json" if k == "metrics" else "protobuf",
                                              meta if k == "metrics" else raw)
                   for k, t in TOPICS.items()}

    def image(self, key: str, stamp: int, arr: np.ndarray, encoding: str) -> None:
        msg = RawImage(frame_id="camera", width=arr.shape[1], height=arr.shape[0],
                       encoding=encoding, step=arr.shape[1] * (3 if arr.ndim == 3 else 1),
                       data=np.ascontiguousarray(arr).tobytes())
        msg.timestamp.FromNanoseconds(stamp)
        self.w.add_message(self.ch[key], log_time=stamp, data=msg.SerializeToString(),
                           publish_time=stamp)

    def json(self, key: str, stamp: int, doc: dict[str, Any]) -> None:
        self.w.add_message(self.ch[key], log_time=stamp, data=json.dumps(doc).encode(),
                           publish_time=stamp)


def predict(checkpoint: str | Path, logdirs: Sequence[str | Path], out: str | Path,
            opts: PredictOptions | None = None,
            progress: Callable[[str], None] | None = None) -> PredictSummary:
    """Run the checkpoint's model over every image of the logs; write the prediction MCAP
    atomically."""
    opts = opts or PredictOptions()
    check_output(out, [checkpoint, *logdirs], opts.force)
    loaded = load_checkpoint_model(checkpoint, opts.roster)
    header, model = loaded.header, loaded.model
    m = header.model
    dev = pick_device(opts.device)
    model.to(dev).eval()
    size = m.input_size
    colours = palette(m.label_space)
    classes = SPACES[m.label_space].classes
    summary = PredictSummary(str(out))
    stream = storage.output(storage.location(out), force=opts.force)
    try:
        writer = _Out(stream, {"checkpoint": str(checkpoint), "checkpoint_sha256": loaded.sha256,
                               "model": m.name, "label_space": m.label_space})
        for lf in find_logs(logdirs):
            name = opts.label_space or peek_metadata(lf.path, limits=opts.limits).get(
                "label_space") or m.label_space
            space = label_space(name)
            # masks of another space cannot be scored, but the images are still predicted
            scored = space.target == m.label_space
            for stamp, image, mask in _frames(VehicleLog(lf.path, opts.topics,
                                                         space.red_channel, limits=opts.limits)):
                pred = _predict(model, image, size, dev)
                gt = space.lut[mask] if mask is not None and scored else None
                _write_frame(writer, stamp, image, pred, gt, colours, classes, str(lf.path))
                summary.frames += 1
                summary.labelled += gt is not None
                summary.unscored += mask is not None and not scored
            if progress:
                progress(str(lf.path))
        if summary.frames == 0:
            raise FedrcError("no images to predict in " + ", ".join(map(str, logdirs)))
        writer.w.finish()
        stream.commit()
    except BaseException:
        stream.abort()
        raise
    return summary


def _frames(log: VehicleLog) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """(stamp, RGB image, raw mask or None): labelled frames, then the images without one."""
    unlabeled: list[ImageMessage] = []
    log.on_unlabeled = unlabeled.append
    for f in log.frames():
        yield f.stamp, f.image, f.mask
        while unlabeled:
            yield from _decoded(unlabeled.pop(0), log.limits)
    for msg in unlabeled:
        yield from _decoded(msg, log.limits)


def _decoded(msg: ImageMessage, limits: DecodeLimits
             ) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    from ..vehicle_logs.images import FrameError

    try:
        img = decode_image(msg, True, limits.max_pixels)
    except FrameError:
        return
    yield msg.stamp, np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img, None


@torch.no_grad()
def _predict(model: torch.nn.Module, image: np.ndarray, size: tuple[int, int],
             dev: torch.device) -> np.ndarray:
    """Train ids at the image's own resolution (logits upsampled as `evaluate` does)."""
    x, _ = to_tensors([Sample(resize_image(image, size), np.zeros(size, np.uint8))])
    logits = model(x.to(dev)).float()
    up = F.interpolate(logits, size=image.shape[:2], mode="bilinear", align_corners=False)
    return up[0].cpu().numpy().argmax(axis=0).astype(np.uint8)


def _write_frame(out: _Out, stamp: int, image: np.ndarray, pred: np.ndarray,
                 gt: np.ndarray | None, colours: np.ndarray, classes: Sequence[str],
                 log: str) -> None:
    rgb = np.repeat(image[:, :, None], 3, axis=2) if image.ndim == 2 else image
    out.image("image", stamp, rgb, "rgb8")
    out.image("prediction", stamp, pred, "mono8")
    overlay = (rgb * (1 - OVERLAY_ALPHA) + colours[pred] * OVERLAY_ALPHA).astype(np.uint8)
    out.image("overlay", stamp, overlay, "rgb8")
    if gt is None:
        return
    out.image("ground_truth", stamp, gt, "mono8")
    state = np.where(gt == IGNORE, 2, np.where(gt == pred, 0, 1))
    out.image("error", stamp, ERROR_COLOURS[state], "rgb8")
    out.json("metrics", stamp, frame_metrics(pred, gt, classes, stamp, log))


def frame_metrics(pred: np.ndarray, gt: np.ndarray, classes: Sequence[str], stamp: int,
                  log: str) -> dict[str, Any]:
    """Pixel accuracy and per-class IoU of one frame (classes in its prediction or truth)."""
    valid = gt != IGNORE
    c = len(classes)
    conf = np.bincount(gt[valid].astype(np.int64) * c + pred[valid], minlength=c * c)
    conf = conf[: c * c].reshape(c, c)
    inter = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - inter
    iou = {classes[k]: 100.0 * float(inter[k] / union[k]) for k in range(c) if union[k] > 0}
    total = int(valid.sum())
    return {"timestamp": {"sec": stamp // 1_000_000_000, "nsec": stamp % 1_000_000_000},
            "log": log, "pixel_accuracy": 100.0 * float(inter.sum() / total) if total else 0.0,
            "mIoU": float(np.mean(list(iou.values()))) if iou else 0.0, "IoU": iou}
