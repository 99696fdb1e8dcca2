"""Reading one vehicle log: paired (image, mask) frames and a per-file loss report."""

from __future__ import annotations

import contextlib
import io
import struct
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.records import Channel, Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2._vendor.rosidl_adapter.parser import InvalidSpecification, InvalidValue
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

from ..files.storage import location
from .images import FrameError, ImageMessage, decode_image, decode_mask, from_decoded, from_json
from .limits import DEFAULT_LIMITS, DecodeLimits
from .records import ScanResult, peek_metadata, scan

IMAGE_TOPIC = "/camera/image"
MASK_TOPIC = "/camera/labels"
META_NAME = "fedrc"
MAX_PENDING = 64  # unmatched messages held (per topic) while waiting for a partner ...
MAX_PENDING_BYTES = 256 << 20  # ... and their bytes; beyond either, the oldest is given up
# What the message decoders raise on damaged bytes: mcap-ros2's CDR reader (struct.error,
# IndexError, ValueError, RuntimeError for seeks outside the data), protobuf's DecodeError,
# the mcap package's own errors. Anything else is our bug and is not swallowed.
DECODER_ERRORS = (struct.error, IndexError, ValueError, RuntimeError, DecodeError, McapError)
# What building a decoder from a schema raises on bad schema text: mcap-ros2's message
# definition parser (InvalidSpecification and its subclasses, InvalidValue for a constant or
# default of the wrong type, NameError for a name against its pattern, TypeError for a
# constant of a non-primitive type, NotImplementedError for types it does not know), and
# the decoders' errors above; the kinds come from the schema-text fuzz target
# (tests/fuzzing.py, run_schema_text).
SCHEMA_ERRORS = (InvalidSpecification, InvalidValue, NameError, NotImplementedError, TypeError,
                 *DECODER_ERRORS)


@dataclass(frozen=True)
class Topics:
    image: str = IMAGE_TOPIC
    mask: str = MASK_TOPIC


DEFAULT_TOPICS = Topics()
MAX_REASONS = 16  # distinct skip reasons kept per file


@dataclass
class FileReport:
    """What one log yielded and what it lost."""

    path: str
    vehicle_id: str | None = None
    label_space: str | None = None
    image_messages: int = 0
    mask_messages: int = 0
    pairs: int = 0
    unlabeled: int = 0  # images without a mask of the same stamp
    orphan_masks: int = 0
    skipped: int = 0  # frames (image or mask) that failed to decode
    skip_reasons: dict[str, int] = field(default_factory=dict)  # why, with counts
    outside_labels: int = 0  # mask pixels whose value is outside the label space
    image_size: list[int] | None = None  # [width, height] of the first labelled frame
    first_stamp: int | None = None
    last_stamp: int | None = None
    complete: bool = False
    chunks: int = 0
    chunks_lost: int = 0
    unknown_channel: int = 0  # messages dropped: no intact record defines their channel
    damage: list[dict[str, object]] = field(default_factory=list)
    topics: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        """Every field; ``unknown_channel`` only when messages were lost that way (the
        documents of intact logs are as they were before it existed)."""
        out = dict(self.__dict__)
        if not self.unknown_channel:
            del out["unknown_channel"]
        return out


@dataclass
class Frame:
    """One labelled frame: RGB (or mono) image and raw mask values, with its stamp."""

    stamp: int
    image: np.ndarray
    mask: np.ndarray


class _Decoders:
    def __init__(self) -> None:
        self._factories = [Ros2Decoders(), ProtobufDecoders()]
        self._cache: dict[int, Callable[[bytes], ImageMessage]] = {}

    def for_channel(self, channel: Channel, schema: Schema | None,
                    ) -> Callable[[bytes], ImageMessage]:
        fn = self._cache.get(channel.id)
        if fn is not None:
            return fn
        if schema is None:
            raise FrameError(f"channel {channel.topic} has no schema")
        name = schema.name
        if channel.message_encoding == "json":
            fn = lambda data, _n=name: from_json(_n, data)  # noqa: E731
        else:
            fn = self._decoder(channel, schema)
        self._cache[channel.id] = fn
        return fn

    def _decoder(self, channel: Channel, schema: Schema) -> Callable[[bytes], ImageMessage]:
        """The channel's decoder; a schema the decoder libraries cannot parse (a bogus ROS 2
        field definition, a damaged protobuf descriptor) is damage of that channel: each
        of its messages is skipped and counted with the reason."""
        name = schema.name
        try:
            decoder = None
            # mcap-ros2's vendored parser prints its complaints to stderr before raising;
            # the reason is recorded as damage instead
            with contextlib.redirect_stderr(io.StringIO()):
                for f in self._factories:
                    decoder = f.decoder_for(channel.message_encoding, schema)
                    if decoder is not None:
                        break
        except SCHEMA_ERRORS as exc:
            reason = f"schema {name[:80]!r} cannot be parsed ({type(exc).__name__})"

            def refuse(data: bytes) -> ImageMessage:
                raise FrameError(reason)

            return refuse
        if decoder is None:
            raise FrameError(
                f"no decoder for {channel.message_encoding}/{schema.encoding} ({name})"
            )
        decode = decoder

        def normalised(data: bytes) -> ImageMessage:
            return from_decoded(name, decode(data))

        return normalised


Transform = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
_Decoded = tuple[np.ndarray, np.ndarray, tuple[int, int]] | str  # arrays and size, or why not


class VehicleLog:
    """Iterate a log's labelled frames; ``report`` is complete once iteration ends."""

    def __init__(
        self,
        path: str | Path,
        topics: Topics = DEFAULT_TOPICS,
        red_channel_masks: bool | Callable[[str | None], bool] = False,
        rgb: bool = True,
        limits: DecodeLimits = DEFAULT_LIMITS,
        digest: Any = None,
    ) -> None:
        """``red_channel_masks``: read masks from the red channel; or a function of the
        log's own label space (its fedrc metadata record), asked once that is known, so
        that no separate pass looks for the record. ``digest``: a hashlib object fed the
        file's bytes as they are read (complete once the frames are exhausted), so that
        hashing costs no second read."""
        self.digest = digest
        self._red_for = red_channel_masks if callable(red_channel_masks) else None
        self._declared: str | None = None
        self._declared_known = False
        self.path = location(path)
        self.limits = limits
        self.topics = topics
        self.red = red_channel_masks if isinstance(red_channel_masks, bool) else False
        self.rgb = rgb  # False: images in any channel order (enough for statistics)
        self.report = FileReport(str(self.path))
        self.scan = ScanResult()
        # called with each image message that found no mask (before it is counted unlabeled)
        self.on_unlabeled: Callable[[ImageMessage], None] | None = None

    def messages(self) -> Iterator[tuple[str, ImageMessage]]:
        """(``"image"`` or ``"mask"``, normalised message), undecodable ones counted."""
        decoders = _Decoders()
        rep = self.report
        for channel, message in scan(self.path, self.scan, self.limits, self.digest):
            topic = channel.topic
            t = rep.topics.setdefault(topic, {"count": 0, "type": None, "encoding":
                                              channel.message_encoding})
            t["count"] += 1
            schema = self.scan.schemas.get(channel.schema_id)
            if t["type"] is None and schema is not None:
                t["type"] = schema.name
            if topic not in (self.topics.image, self.topics.mask):
                continue
            kind = "image" if topic == self.topics.image else "mask"
            if kind == "image":
                rep.image_messages += 1
            else:
                rep.mask_messages += 1
            try:
                msg = decoders.for_channel(channel, schema)(message.data)
            except FrameError as exc:
                self._skip(str(exc))
                continue
            except DECODER_ERRORS as exc:
                self._skip(f"undecodable {kind} message ({type(exc).__name__})")
                continue
            yield kind, msg

    def frames(self, pool: Executor | None = None, depth: int = 8,
               transform: Transform | None = None) -> Iterator[Frame]:
        """Labelled frames in stamp-pairing order; decoding failures skip the frame.

        With ``pool``, frames are decoded (and ``transform``ed, e.g. resized) on its threads,
        at most ``depth`` ahead of the consumer, and come out in the same order: OpenCV's
        decoders release the GIL, so decoding uses every core while the consumer works."""
        pending: deque[tuple[ImageMessage, Future[_Decoded]]] = deque()
        for img, mask in self._pairs():
            if self._red_for is not None and not self._declared_known:
                self.red = self._red_for(self.declared_space())
            if pool is None:
                frame = self._account(img, self._decode(img, mask, transform))
                if frame is not None:
                    yield frame
                continue
            pending.append((img, pool.submit(self._decode, img, mask, transform)))
            while len(pending) > depth or (pending and pending[0][1].done()):
                first, fut = pending.popleft()
                frame = self._account(first, fut.result())
                if frame is not None:
                    yield frame
        while pending:
            first, fut = pending.popleft()
            frame = self._account(first, fut.result())
            if frame is not None:
                yield frame
        self._finish()

    def declared_space(self) -> str | None:
        """The label space the log's first fedrc metadata record names (None: none): from
        the records read so far when it came before them, else by peeking at the file
        (``peek_metadata``, the same record)."""
        if not self._declared_known:
            meta = self.scan.first_metadata.get(META_NAME)
            if meta is None:
                meta = peek_metadata(self.path, META_NAME, self.limits)
            self._declared = meta.get("label_space") or None
            self._declared_known = True
        return self._declared

    def _pairs(self) -> Iterator[tuple[ImageMessage, ImageMessage]]:
        """(image, mask) messages paired by stamp; the unpaired are counted."""
        rep = self.report
        images: OrderedDict[int, ImageMessage] = OrderedDict()
        masks: OrderedDict[int, ImageMessage] = OrderedDict()
        held = {"image": 0, "mask": 0}
        for kind, msg in self.messages():
            mine, other = (images, masks) if kind == "image" else (masks, images)
            partner = other.pop(msg.stamp, None)
            if partner is None:
                if msg.stamp in mine:  # duplicate stamp: the earlier one stays unpaired
                    held[kind] -= len(mine[msg.stamp].data)
                    self._unpaired(kind, mine[msg.stamp])
                mine[msg.stamp] = msg
                held[kind] += len(msg.data)
                while len(mine) > MAX_PENDING or held[kind] > MAX_PENDING_BYTES:
                    _, old = mine.popitem(last=False)
                    held[kind] -= len(old.data)
                    self._unpaired(kind, old)
                continue
            held["mask" if kind == "image" else "image"] -= len(partner.data)
            yield (msg, partner) if kind == "image" else (partner, msg)
        for msg in images.values():
            self._unpaired("image", msg)
        rep.orphan_masks += len(masks)

    def _skip(self, reason: str) -> None:
        """Count a skipped frame and keep its reason (how many times each reason occurred)."""
        self.report.skipped += 1
        reasons = self.report.skip_reasons
        if reason in reasons or len(reasons) < MAX_REASONS:
            reasons[reason] = reasons.get(reason, 0) + 1

    def _unpaired(self, kind: str, msg: ImageMessage) -> None:
        if kind == "image":
            self.report.unlabeled += 1
            if self.on_unlabeled is not None:
                self.on_unlabeled(msg)
        else:
            self.report.orphan_masks += 1

    def _decode(self, img: ImageMessage, mask: ImageMessage, transform: Transform | None
                ) -> _Decoded:
        """Decode one pair (safe on any thread: touches no shared state): the arrays, or
        why the frame is skipped."""
        try:
            image = decode_image(img, self.rgb, self.limits.max_pixels)
            labels = decode_mask(mask, self.red, self.limits.max_pixels)
        except FrameError as exc:
            return str(exc)
        if image.shape[:2] != labels.shape[:2]:
            return (f"image {image.shape[1]}x{image.shape[0]} and mask "
                    f"{labels.shape[1]}x{labels.shape[0]} differ in size")
        size = (int(image.shape[1]), int(image.shape[0]))
        if transform is not None:
            image, labels = transform(image, labels)
        return image, labels, size

    def _account(self, img: ImageMessage, decoded: _Decoded) -> Frame | None:
        """Count a decoded pair in the report (on the consumer's thread)."""
        if isinstance(decoded, str):
            self._skip(decoded)
            return None
        image, labels, size = decoded
        rep = self.report
        rep.pairs += 1
        if rep.image_size is None:
            rep.image_size = list(size)
        rep.first_stamp = img.stamp if rep.first_stamp is None else min(rep.first_stamp, img.stamp)
        rep.last_stamp = img.stamp if rep.last_stamp is None else max(rep.last_stamp, img.stamp)
        return Frame(img.stamp, image, labels)

    def _finish(self) -> None:
        rep, sc = self.report, self.scan
        meta = sc.metadata.get(META_NAME, {})
        rep.vehicle_id = meta.get("vehicle_id") or None
        rep.label_space = meta.get("label_space") or None
        rep.complete = sc.complete
        rep.chunks, rep.chunks_lost = sc.chunks, sc.chunks_lost
        rep.unknown_channel = sc.unknown_channel
        rep.damage = [d.to_json() for d in sc.damage]

