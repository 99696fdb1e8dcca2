"""Writing vehicle logs: ROS 2 sensor_msgs images and masks in MCAP (ros2 profile, cdr).

ROS 2 tools and Foxglove open the result. Used by ``fedrc import``, the examples and tests.
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from ..errors import FedrcError
from ..files.atomic import write_bytes
from .reader import IMAGE_TOPIC, MASK_TOPIC, META_NAME

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_SEP = "=" * 80 + "\n"
IMAGE_MSGDEF = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data\n"
    + _SEP + "MSG: std_msgs/Header\n" + _HEADER
    + _SEP + "MSG: builtin_interfaces/Time\n" + _TIME
)
COMPRESSED_MSGDEF = (
    "std_msgs/Header header\nstring format\nuint8[] data\n"
    + _SEP + "MSG: std_msgs/Header\n" + _HEADER
    + _SEP + "MSG: builtin_interfaces/Time\n" + _TIME
)


@dataclass(frozen=True)
class LabelledFrame:
    """One frame to write. ``image_bytes``/``mask_bytes``: already-encoded PNG or JPEG to
    carry over unchanged (e.g. from a dataset); else the arrays are encoded."""

    stamp: int
    image: np.ndarray | None = None  # RGB uint8
    mask: np.ndarray | None = None  # H x W uint8
    image_bytes: bytes | None = None
    image_format: str = "png"
    mask_bytes: bytes | None = None


def _header(stamp: int, frame_id: str) -> dict[str, object]:
    return {"stamp": {"sec": stamp // 1_000_000_000, "nanosec": stamp % 1_000_000_000},
            "frame_id": frame_id}


def _png(arr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise FedrcError("PNG encoding failed")
    return bytes(buf.tobytes())


def write_vehicle_log(
    path: str | Path,
    frames: Iterable[LabelledFrame],
    vehicle_id: str | None = None,
    label_space: str | None = None,
    image_encoding: str = "png",  # png | jpeg | rgb8 | bgr8 | mono8 (raw Image)
    chunk_size: int = 1 << 20,
    compression: str = "zstd",
    force: bool = False,
    topics: tuple[str, str] = (IMAGE_TOPIC, MASK_TOPIC),
) -> int:
    """Write a log atomically; returns the number of frames written."""
    buf = io.BytesIO()
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE}[compression]
    w = Ros2Writer(buf, chunk_size=chunk_size, compression=comp)
    raw_schema = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
    comp_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_MSGDEF)
    meta = {}
    if vehicle_id:
        meta["vehicle_id"] = vehicle_id
    if label_space:
        meta["label_space"] = label_space
    if meta:  # first in the file, so that a log cut short still names its vehicle
        w._writer.add_metadata(META_NAME, meta)  # mcap_ros2 exposes no metadata call
    count = 0
    for f in frames:
        hdr = _header(f.stamp, "camera")
        if f.image_bytes is not None:
            w.write_message(topics[0], comp_schema,
                            {"header": hdr, "format": f.image_format, "data": f.image_bytes},
                            log_time=f.stamp)
        elif f.image is not None:
            _write_image(w, topics[0], raw_schema, comp_schema, hdr, f.image, image_encoding,
                         f.stamp)
        if f.mask_bytes is not None:
            w.write_message(topics[1], comp_schema,
                            {"header": hdr, "format": "png", "data": f.mask_bytes},
                            log_time=f.stamp)
        elif f.mask is not None:
            mask = np.ascontiguousarray(f.mask, dtype=np.uint8)
            h, wd = mask.shape
            w.write_message(topics[1], raw_schema,
                            {"header": hdr, "height": h, "width": wd, "encoding": "mono8",
                             "is_bigendian": 0, "step": wd, "data": mask.tobytes()},
                            log_time=f.stamp)
        count += 1
    w.finish()
    write_bytes(path, buf.getvalue(), force=force)
    return count


def _write_image(w: Ros2Writer, topic: str, raw_schema: object, comp_schema: object,
                 hdr: dict[str, object], image: np.ndarray, encoding: str, stamp: int) -> None:
    rgb = np.ascontiguousarray(image, dtype=np.uint8)
    if encoding in ("png", "jpeg"):
        ext = ".png" if encoding == "png" else ".jpg"
        bgr = rgb[:, :, ::-1] if rgb.ndim == 3 else rgb
        ok, data = cv2.imencode(ext, np.ascontiguousarray(bgr))
        if not ok:
            raise FedrcError(f"{encoding} encoding failed")
        w.write_message(topic, comp_schema,  # type: ignore[arg-type]
                        {"header": hdr, "format": encoding, "data": data.tobytes()},
                        log_time=stamp)
        return
    if encoding == "bgr8":
        rgb = np.ascontiguousarray(rgb[:, :, ::-1])
    elif encoding == "mono8" and rgb.ndim == 3:
        raise FedrcError("mono8 needs a single-channel image")
    h, wd = rgb.shape[:2]
    ch = 1 if rgb.ndim == 2 else rgb.shape[2]
    w.write_message(topic, raw_schema,  # type: ignore[arg-type]
                    {"header": hdr, "height": h, "width": wd, "encoding": encoding,
                     "is_bigendian": 0, "step": wd * ch, "data": rgb.tobytes()},
                    log_time=stamp)
