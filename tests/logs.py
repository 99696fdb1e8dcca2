"""Frames with known pixels, and the statistics a test expects from them."""

from __future__ import annotations

import numpy as np

from fedrc_edge.maths.stats import Gaussian


def frames(n: int, seed: int = 0, h: int = 24, w: int = 32, classes: int = 11
           ) -> list[tuple[int, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(1_700_000_000_000_000_000 + i * 50_000_000,
             rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
             rng.integers(0, classes, (h, w), dtype=np.uint8)) for i in range(n)]


def expected_vehicle(images: list[np.ndarray]) -> Gaussian:
    """Eq. 6 per image by a plain float64 two-pass computation, then Eq. 7."""
    mus, vs = [], []
    for img in images:
        x = img.astype(np.float64).reshape(-1)
        if img.ndim == 2:
            x = np.repeat(x, 3)
        mu = x.mean()
        mus.append(mu)
        vs.append(((x - mu) ** 2).sum() / (x.size - 1))
    n = len(images)
    return Gaussian(n, float(np.sum(mus) / n), float(np.sum(vs) / n**2))
