"""Per-image statistics vs PNG decoding of the same 2048x1024 RGB image (issue: at most 5%).

    python benchmarks/bench_stats.py
"""

from __future__ import annotations

import cv2
import numpy as np
from common import best, machine

from fedrc_edge.maths.stats import image_moments, image_sums


def naive(img: np.ndarray) -> tuple[float, float]:
    x = img.astype(np.float64)
    return float(x.mean()), float(x.var(ddof=1))


def main() -> None:
    rng = np.random.default_rng(0)
    # a street-like image: smooth gradients plus noise, so PNG compresses as real frames do
    yy, xx = np.mgrid[0:1024, 0:2048]
    base = np.stack([(xx // 8) % 256, (yy // 4) % 256, ((xx + yy) // 16) % 256], axis=2)
    img = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
    ok, png = cv2.imencode(".png", img)
    assert ok
    data = np.frombuffer(png.tobytes(), np.uint8)
    t_decode = best(lambda: cv2.imdecode(data, cv2.IMREAD_UNCHANGED), 7)
    t_stats = best(lambda: image_moments(image_sums(img)), 15)
    t_naive = best(lambda: naive(img), 5)
    print(f"machine: {machine()}")
    print(f"PNG decode 2048x1024x3     {t_decode * 1e3:8.2f} ms")
    print(f"fedrc image statistics     {t_stats * 1e3:8.2f} ms  "
          f"({t_stats / t_decode * 100:.2f}% of decode)")
    print(f"naive float64 numpy        {t_naive * 1e3:8.2f} ms  "
          f"({t_naive / t_decode * 100:.1f}% of decode)")


if __name__ == "__main__":
    main()
