"""Image and mask messages -> numpy arrays.

Accepted (formats/vehicle-log.md): ROS 2 sensor_msgs/msg/Image and CompressedImage (cdr),
Foxglove RawImage and CompressedImage (protobuf or JSON). Decoded images are H x W x 3 RGB
uint8 (alpha dropped, mono replicated lazily by the consumers); masks are H x W uint8.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..errors import FedrcError

MAX_SIDE = 16384
RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1,
                "8uc3": 3, "8uc4": 4}
LOSSY = ("jpeg", "jpg")


class FrameError(ValueError):
    """One frame that cannot be decoded: it is skipped and counted, never fatal."""


@dataclass(frozen=True)
class ImageMessage:
    """The parts of an image message the tool needs, whatever its wire type."""

    stamp: int  # header stamp (ROS 2) or timestamp (Foxglove), in nanoseconds
    data: bytes
    encoding: str = ""  # raw images: rgb8, bgr8, ...
    width: int = 0
    height: int = 0
    step: int = 0
    format: str = ""  # compressed images: jpeg, png, ...

    @property
    def compressed(self) -> bool:
        return bool(self.format) or not self.encoding


def _stamp_ros(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def from_decoded(schema_name: str, msg: Any) -> ImageMessage:
    """Normalise a decoded ROS 2 or protobuf message."""
    name = schema_name.replace("/msg/", "/")
    if name == "sensor_msgs/Image":
        return ImageMessage(_stamp_ros(msg.header), bytes(msg.data), str(msg.encoding),
                            int(msg.width), int(msg.height), int(msg.step))
    if name == "sensor_msgs/CompressedImage":
        return ImageMessage(_stamp_ros(msg.header), bytes(msg.data), format=str(msg.format))
    if name == "foxglove.RawImage":
        ts = msg.timestamp
        return ImageMessage(int(ts.seconds) * 1_000_000_000 + int(ts.nanos), bytes(msg.data),
                            str(msg.encoding), int(msg.width), int(msg.height), int(msg.step))
    if name == "foxglove.CompressedImage":
        ts = msg.timestamp
        return ImageMessage(int(ts.seconds) * 1_000_000_000 + int(ts.nanos), bytes(msg.data),
                            format=str(msg.format))
    raise FrameError(f"unsupported message type {schema_name}")


def from_json(schema_name: str, data: bytes) -> ImageMessage:
    """Foxglove JSON messages: data is base64, timestamp is {sec, nsec}."""
    try:
        obj = json.loads(data)
        ts = obj.get("timestamp") or {}
        stamp = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
        payload = base64.b64decode(obj.get("data", ""), validate=True)
    except (ValueError, AttributeError, TypeError) as exc:
        raise FrameError(f"bad JSON image message: {exc}") from exc
    if schema_name == "foxglove.RawImage":
        return ImageMessage(stamp, payload, str(obj.get("encoding", "")), int(obj.get("width", 0)),
                            int(obj.get("height", 0)), int(obj.get("step", 0)))
    if schema_name == "foxglove.CompressedImage":
        return ImageMessage(stamp, payload, format=str(obj.get("format", "")))
    raise FrameError(f"unsupported JSON message type {schema_name}")


def _raw(msg: ImageMessage) -> np.ndarray:
    enc = msg.encoding.lower()
    ch = RAW_CHANNELS.get(enc)
    if ch is None:
        raise FrameError(f"unsupported raw encoding {msg.encoding!r}")
    w, h = msg.width, msg.height
    if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
        raise FrameError(f"implausible image size {w}x{h}")
    step = msg.step or w * ch
    if step < w * ch or len(msg.data) < step * (h - 1) + w * ch:
        raise FrameError(f"raw image data too short for {w}x{h} {msg.encoding}")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if len(buf) < step * h:
        buf = np.concatenate([buf, np.zeros(step * h - len(buf), np.uint8)])
    arr = buf[: step * h].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc in ("bgr8", "bgra8"):
        arr = arr[:, :, 2::-1]
    elif ch == 4:
        arr = arr[:, :, :3]
    return arr[:, :, 0] if ch == 1 else arr


def decode_image(msg: ImageMessage, rgb: bool = True) -> np.ndarray:
    """RGB H x W x 3 (or H x W for mono) uint8; with ``rgb=False`` the channels come in
    whatever order is cheapest (statistics do not depend on it)."""
    if not msg.compressed:
        return _raw(msg)
    arr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise FrameError(f"undecodable {msg.format or 'compressed'} image")
    if arr.dtype != np.uint8:
        raise FrameError(f"image is {arr.dtype}, only 8-bit images are supported")
    if arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[:, :, :3]
    if arr.ndim == 3 and rgb:
        arr = arr[:, :, ::-1]  # OpenCV decodes to BGR
    return arr


def is_lossy(msg: ImageMessage) -> bool:
    fmt = msg.format.lower()
    return msg.compressed and any(tag in fmt for tag in LOSSY)


def decode_mask(msg: ImageMessage, red_channel: bool = False) -> np.ndarray:
    """H x W uint8 class ids. A lossy mask is a user error (not a damaged frame)."""
    if is_lossy(msg):
        raise FedrcError("a mask is JPEG-compressed; masks must be lossless (png or raw mono8)")
    if msg.compressed:
        arr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise FrameError("undecodable mask")
        if arr.dtype != np.uint8:
            raise FrameError(f"mask is {arr.dtype}, masks must be 8-bit")
        if arr.ndim == 3:  # colour PNG: CARLA-style tag in red, else the first channel
            arr = arr[:, :, 2] if red_channel else arr[:, :, 0]
        return arr
    arr = _raw(msg)
    return arr[:, :, 0] if arr.ndim == 3 else arr  # raw colour is RGB by now: red first
