"""Image and mask messages -> numpy arrays.

Accepted (formats/vehicle-log.md): ROS 2 sensor_msgs/msg/Image and CompressedImage (cdr),
Foxglove RawImage and CompressedImage (protobuf or JSON). Decoded images are H x W x 3 RGB
uint8 (alpha dropped, mono replicated lazily by the consumers); masks are H x W uint8.
"""

from __future__ import annotations

import base64
import struct
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..errors import FedrcError
from ..files import bounded_json
from .limits import DEFAULT_LIMITS

MAX_SIDE = 65535  # PNG and JPEG headers hold up to 2^31 and 2^16; --max-pixels bounds area
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8"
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


def _field(msg: Any, name: str, kind: type) -> Any:
    """A decoded message's field, of the kind its standard type has. A message decoded by a
    schema that only borrows the type's name may lack it or hold another kind (an integer
    ``data`` would make ``bytes()`` allocate that many bytes): that frame is damage."""
    value = getattr(msg, name, None)
    if kind is bytes and isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind is str and isinstance(value, str):
        return value
    if kind is object and value is not None:
        return value
    raise FrameError(f"message without the standard field {name!r} "
                     f"(a {type(value).__name__}; its schema is not the standard one)")


def _stamp_ros(msg: Any) -> int:
    stamp = _field(_field(msg, "header", object), "stamp", object)
    return _field(stamp, "sec", int) * 1_000_000_000 + _field(stamp, "nanosec", int)


def _stamp_foxglove(msg: Any) -> int:
    ts = _field(msg, "timestamp", object)
    return _field(ts, "seconds", int) * 1_000_000_000 + _field(ts, "nanos", int)


def from_decoded(schema_name: str, msg: Any) -> ImageMessage:
    """Normalise a decoded ROS 2 or protobuf message."""
    name = schema_name.replace("/msg/", "/")
    if name in ("sensor_msgs/Image", "foxglove.RawImage"):
        stamp = _stamp_ros(msg) if name == "sensor_msgs/Image" else _stamp_foxglove(msg)
        return ImageMessage(stamp, _field(msg, "data", bytes), _field(msg, "encoding", str),
                            _field(msg, "width", int), _field(msg, "height", int),
                            _field(msg, "step", int))
    if name in ("sensor_msgs/CompressedImage", "foxglove.CompressedImage"):
        stamp = _stamp_ros(msg) if name == "sensor_msgs/CompressedImage" \
            else _stamp_foxglove(msg)
        return ImageMessage(stamp, _field(msg, "data", bytes),
                            format=_field(msg, "format", str))
    raise FrameError(f"unsupported message type {schema_name}")


def from_json(schema_name: str, data: bytes) -> ImageMessage:
    """Foxglove JSON messages: data is base64, timestamp is {sec, nsec}."""
    try:
        obj = bounded_json.loads(data, max_depth=8)
        ts = obj.get("timestamp") or {}
        stamp = _json_int(ts.get("sec", 0)) * 1_000_000_000 + _json_int(ts.get("nsec", 0))
        payload = base64.b64decode(obj.get("data", ""), validate=True)
        if schema_name == "foxglove.RawImage":
            return ImageMessage(stamp, payload, str(obj.get("encoding", "")),
                                _json_int(obj.get("width", 0)), _json_int(obj.get("height", 0)),
                                _json_int(obj.get("step", 0)))
    except (ValueError, AttributeError, TypeError) as exc:
        raise FrameError(f"bad JSON image message: {exc}") from exc
    if schema_name == "foxglove.CompressedImage":
        return ImageMessage(stamp, payload, format=str(obj.get("format", "")))
    raise FrameError(f"unsupported JSON message type {schema_name}")


def _json_int(value: object) -> int:
    """An integer field of a JSON message (JSON writers may emit 640.0 for 640)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise ValueError(f"expected an integer, got {value!r}")
    return int(value)


def _check_area(w: int, h: int, max_pixels: int, what: str) -> None:
    if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
        raise FrameError(f"implausible {what} size {w}x{h}")
    if w * h > max_pixels:
        raise FrameError(f"{what} of {w}x{h} is above the limit of {max_pixels} pixels "
                         "(--max-pixels)")


def compressed_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR or a JPEG's SOF marker, read before decoding; any
    other format is refused (vehicle logs carry png and jpeg). Hand-written because OpenCV
    has no header-only read (imdecode allocates the declared size first) and Pillow, which
    has one, is not otherwise a dependency; both headers are a few fixed fields."""
    if data[:8] == PNG_MAGIC:
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise FrameError("PNG without an IHDR header")
        w, h = struct.unpack_from(">II", data, 16)
        return w, h
    if data[:2] == JPEG_MAGIC:
        return _jpeg_size(data)
    raise FrameError("compressed image is neither PNG nor JPEG")


def _jpeg_size(data: bytes) -> tuple[int, int]:
    pos, end = 2, len(data)
    while pos + 4 <= end:
        if data[pos] != 0xFF:
            raise FrameError("JPEG markers are damaged")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if pos + 9 > end:
                break
            h, w = struct.unpack_from(">HH", data, pos + 5)
            return w, h
        if length < 2:
            raise FrameError("JPEG segment length is damaged")
        pos += 2 + length
    raise FrameError("JPEG without a frame header (SOF)")


def _imdecode(data: bytes, max_pixels: int, what: str) -> np.ndarray:
    w, h = compressed_size(data)
    _check_area(w, h, max_pixels, what)
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise FrameError(f"undecodable {what}: {str(exc).strip().splitlines()[-1]}") from exc
    if arr is None:
        raise FrameError(f"undecodable {what}")
    if arr.shape[:2] != (h, w):
        raise FrameError(f"{what} decodes to {arr.shape[1]}x{arr.shape[0]}, its header says "
                         f"{w}x{h}")
    return arr


def _raw(msg: ImageMessage, max_pixels: int) -> np.ndarray:
    enc = msg.encoding.lower()
    ch = RAW_CHANNELS.get(enc)
    if ch is None:
        raise FrameError(f"unsupported raw encoding {msg.encoding!r}")
    w, h = msg.width, msg.height
    _check_area(w, h, max_pixels, "image")
    step = msg.step or w * ch
    if step < w * ch or step > len(msg.data) or len(msg.data) < step * (h - 1) + w * ch:
        raise FrameError(f"raw image data ({len(msg.data)} bytes, step {step}) does not fit "
                         f"{w}x{h} {msg.encoding}")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    # rows of ``step`` bytes, the last one possibly without its padding: a strided view, no
    # copy and no padding of a short buffer
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, w * ch), strides=(step, 1),
                                           writeable=False)
    arr = rows.reshape(h, w, ch)
    if enc in ("bgr8", "bgra8"):
        arr = arr[:, :, 2::-1]
    elif ch == 4:
        arr = arr[:, :, :3]
    return arr[:, :, 0] if ch == 1 else arr


def decode_image(msg: ImageMessage, rgb: bool = True,
                 max_pixels: int = DEFAULT_LIMITS.max_pixels) -> np.ndarray:
    """RGB H x W x 3 (or H x W for mono) uint8; with ``rgb=False`` the channels come in
    whatever order is cheapest (statistics do not depend on it). The size is checked against
    ``max_pixels`` from the message fields or the PNG/JPEG header before decoding."""
    if not msg.compressed:
        return _raw(msg, max_pixels)
    arr = _imdecode(msg.data, max_pixels, "image")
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


def decode_mask(msg: ImageMessage, red_channel: bool = False,
                max_pixels: int = DEFAULT_LIMITS.max_pixels) -> np.ndarray:
    """H x W uint8 class ids. A lossy mask (by its format field or its bytes) is a user
    error, not a damaged frame."""
    if is_lossy(msg) or (msg.compressed and msg.data[:2] == JPEG_MAGIC):
        raise FedrcError("a mask is JPEG-compressed; masks must be lossless (png or raw mono8)")
    if msg.compressed:
        arr = _imdecode(msg.data, max_pixels, "mask")
        if arr.dtype != np.uint8:
            raise FrameError(f"mask is {arr.dtype}, masks must be 8-bit")
        if arr.ndim == 3:  # colour PNG: CARLA-style tag in red, else the first channel
            arr = arr[:, :, 2] if red_channel else arr[:, :, 0]
        return arr
    arr = _raw(msg, max_pixels)
    return arr[:, :, 0] if arr.ndim == 3 else arr  # raw colour is RGB by now: red first
