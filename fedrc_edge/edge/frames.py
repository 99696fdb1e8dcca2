"""Training frames of one vehicle: streamed from its logs, resized, with a bounded cache.

Frames are kept preprocessed (uint8 at the training input size). When a vehicle's frames fit
in the cache they are decoded once and reshuffled every epoch; otherwise each epoch streams
the logs again through a bounded shuffle buffer, so memory never grows with the log size.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..files import storage
from ..files.storage import Location
from ..maths.labels import LabelSpace
from ..maths.resizing import resize_image, resize_mask
from ..vehicle_logs.fleet import KeptFrames
from ..vehicle_logs.limits import DEFAULT_LIMITS, DecodeLimits
from ..vehicle_logs.reader import DEFAULT_TOPICS, Topics, VehicleLog

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SHUFFLE_BUFFER = 64


@dataclass(frozen=True)
class Sample:
    image: np.ndarray  # H x W x 3 uint8 RGB at the input size
    mask: np.ndarray  # H x W uint8 train ids (255 ignore)


def preprocess(image: np.ndarray, mask: np.ndarray, space: LabelSpace,
               size: tuple[int, int]) -> Sample:
    """Resize (image bilinear, mask nearest) and map raw mask values to train ids."""
    return Sample(resize_image(image, size), space.lut[resize_mask(mask, size)])



def to_tensors(samples: Sequence[Sample]) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch of normalised float images (N,3,H,W) and long masks (N,H,W)."""
    imgs = torch.from_numpy(np.stack([s.image for s in samples])).permute(0, 3, 1, 2)
    x = imgs.float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    x = (x - mean) / std
    y = torch.from_numpy(np.stack([s.mask for s in samples]).astype(np.int64))
    return x, y


def augment(sample: Sample, rng: np.random.Generator, flip: bool, crop: bool) -> Sample:
    img, mask = sample.image, sample.mask
    if crop:
        h, w = mask.shape
        scale = rng.uniform(0.6, 1.0)
        ch, cw = max(1, int(h * scale)), max(1, int(w * scale))
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        img = cv2.resize(np.ascontiguousarray(img[y0:y0 + ch, x0:x0 + cw]), (w, h),
                         interpolation=cv2.INTER_LINEAR)
        mask = cv2.resize(np.ascontiguousarray(mask[y0:y0 + ch, x0:x0 + cw]), (w, h),
                          interpolation=cv2.INTER_NEAREST)
    if flip and rng.random() < 0.5:
        img, mask = img[:, ::-1], mask[:, ::-1]
    return Sample(np.ascontiguousarray(img), np.ascontiguousarray(mask))


class FrameCache:
    """Preprocessed frames kept across ingests in one process (`fedrc simulate` runs every
    round on the same logs), at most ``max_frames`` in all. A vehicle's entry is keyed by
    its files' paths, sizes and modification times, the input size, label space and topics,
    so a changed log is decoded again."""

    def __init__(self, max_frames: int = 20000) -> None:
        self.max_frames = max_frames
        self._entries: dict[tuple[object, ...], list[Sample]] = {}
        self._held = 0

    def get(self, key: tuple[object, ...]) -> list[Sample] | None:
        return self._entries.get(key)

    def put(self, key: tuple[object, ...], samples: list[Sample]) -> None:
        if self._held + len(samples) <= self.max_frames:
            self._entries[key] = samples
            self._held += len(samples)


class VehicleFrames:
    """The labelled frames of one vehicle's logs, as training samples."""

    def __init__(self, files: Sequence[Location], space: LabelSpace, size: tuple[int, int],
                 topics: Topics = DEFAULT_TOPICS, cache_frames: int = 512,
                 limits: DecodeLimits = DEFAULT_LIMITS, shared: FrameCache | None = None,
                 kept: Mapping[str, KeptFrames] | None = None, decode_threads: int = 1) -> None:
        self.decode_threads = max(1, decode_threads)
        self.shared = shared
        self.kept = kept or {}
        self.limits = limits
        self.files = list(files)
        self.space = space
        self.size = size
        self.topics = topics
        self.cache_frames = cache_frames
        self._cache: list[Sample] | None = None

    def stream(self, order: Sequence[int] | None = None) -> Iterator[Sample]:
        """The samples of the files (in ``order``): those the statistics pass kept from
        memory, the others decoded."""
        for i in order if order is not None else range(len(self.files)):
            kept = self.kept.get(str(self.files[i]))
            if kept is not None and kept.red == self.space.red_channel:
                for image, mask in zip(kept.images, kept.masks, strict=True):
                    yield Sample(image, self.space.lut[mask])
                continue
            log = VehicleLog(self.files[i], self.topics, red_channel_masks=self.space.red_channel,
                             limits=self.limits)
            if self.decode_threads == 1:
                for frame in log.frames():
                    yield preprocess(frame.image, frame.mask, self.space, self.size)
                continue
            with ThreadPoolExecutor(self.decode_threads) as pool:  # decoded and resized there
                for frame in log.frames(pool, 2 * self.decode_threads, self._resized):
                    yield Sample(frame.image, frame.mask)

    def _resized(self, image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = preprocess(image, mask, self.space, self.size)
        return s.image, s.mask

    def portable(self) -> VehicleFrames:
        """A copy to send to another process: what it has decoded or was handed, without
        this process's cross-call cache."""
        twin = copy.copy(self)
        twin.shared = None
        return twin

    def _key(self) -> tuple[object, ...]:
        facts = [storage.info(p) for p in self.files]
        files = tuple((str(p), None if st is None else (st.size, st.mtime_ns, st.etag))
                      for p, st in zip(self.files, facts, strict=True))
        return (files, self.size, self.space.name, self.topics, self.limits)

    def _cached(self) -> list[Sample] | None:
        key = self._key() if self._cache is None and self.shared is not None else None
        if key is not None and self.shared is not None:
            self._cache = self.shared.get(key)
        if self._cache is None:
            kept: list[Sample] = []
            for s in self.stream():
                kept.append(s)
                if len(kept) > self.cache_frames:
                    self._cache = []  # too many: stream every epoch
                    return None
            self._cache = kept
            if key is not None and self.shared is not None:
                self.shared.put(key, kept)
        return self._cache or None

    def epoch(self, rng: np.random.Generator) -> Iterator[Sample]:
        """One pass over every frame in a seeded random order."""
        cached = self._cached()
        if cached is not None:
            for i in rng.permutation(len(cached)):
                yield cached[int(i)]
            return
        buffer: list[Sample] = []
        for s in self.stream(rng.permutation(len(self.files)).tolist()):
            buffer.append(s)
            if len(buffer) >= SHUFFLE_BUFFER:
                yield buffer.pop(int(rng.integers(len(buffer))))
        while buffer:
            yield buffer.pop(int(rng.integers(len(buffer))))
