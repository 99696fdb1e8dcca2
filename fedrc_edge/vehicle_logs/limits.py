"""Bounds on what one vehicle log may make the reader allocate or loop over.

Every size a log declares (a chunk's uncompressed size, an image's width, height and row
step) is checked against these before it is used; the defaults are far above any camera log
and far below what takes a 24 GiB edge appliance down.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DecodeLimits:
    """``max_chunk_bytes``: a chunk whose records are larger than this once decompressed
    (its declared uncompressed size: the same measure for zstd, lz4 and no compression)
    is damage, and so is any other record larger than this; ``max_chunk_records``: records
    one chunk may hold before the rest of it is given up (bounds the time a chunk of tiny
    records takes); ``max_pixels``: width x height of one image or mask, read from its
    header before it is decoded."""

    max_chunk_bytes: int = 1 << 30
    max_chunk_records: int = 1_000_000
    max_pixels: int = 64_000_000


DEFAULT_LIMITS = DecodeLimits()
