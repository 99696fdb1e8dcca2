"""Procedural street scenes with exact labels (camvid11 ids), for examples, demos and tests.

Each scene has sky, buildings, road, pavement, trees, poles and cars; a city sets the light
(brightness, contrast, tint), so cities differ the way the paper's do: in pixel statistics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..vehicle_logs.writer import LabelledFrame, write_vehicle_log

SKY, BUILDING, POLE, ROAD, PAVEMENT, TREE, CAR = 0, 1, 2, 3, 4, 5, 8
COLOURS = {SKY: (135, 170, 220), BUILDING: (120, 90, 80), POLE: (90, 90, 90),
           ROAD: (80, 80, 85), PAVEMENT: (160, 150, 140), TREE: (60, 120, 50),
           CAR: (170, 30, 40)}


@dataclass(frozen=True)
class City:
    name: str
    brightness: float  # multiplies every colour
    tint: tuple[float, float, float]


CITIES = (City("city-a", 1.0, (1.0, 1.0, 1.0)), City("city-b", 0.55, (1.1, 0.9, 0.8)))


def scene(rng: np.random.Generator, h: int, w: int, city: City) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 image, camvid11 mask)."""
    mask = np.full((h, w), SKY, np.uint8)
    horizon = int(h * rng.uniform(0.4, 0.55))
    x = 0
    while x < w:  # building skyline
        bw = int(rng.integers(w // 8, w // 3))
        top = int(rng.integers(h // 10, horizon))
        mask[top:horizon, x:x + bw] = BUILDING
        x += bw
    for _ in range(int(rng.integers(0, 3))):  # trees
        cx, r = int(rng.integers(0, w)), int(rng.integers(h // 12, h // 6))
        yy, xx = np.ogrid[:h, :w]
        mask[((yy - (horizon - r)) ** 2 + (xx - cx) ** 2) < r * r] = TREE
    mask[horizon:, :] = PAVEMENT
    yy, xx = np.mgrid[horizon:h, 0:w]
    half = (yy - horizon + 1) / max(h - horizon, 1) * w * 0.6 + w * 0.05
    centre = w / 2 + rng.uniform(-0.1, 0.1) * w
    mask[horizon:, :][np.abs(xx - centre) < half] = ROAD
    for _ in range(int(rng.integers(0, 3))):  # cars on the road
        cy = int(rng.integers(horizon + 2, h - 4))
        ch = max(3, int((cy - horizon) * 0.4) + 2)
        cw = ch * 2
        cx = int(centre + rng.uniform(-0.5, 0.5) * half[cy - horizon, 0]) - cw // 2
        mask[max(cy - ch, 0):cy, max(cx, 0):max(cx + cw, 0)] = CAR
    px = int(rng.integers(0, w - 2))  # a pole
    mask[int(h * 0.15):h - 2, px:px + 2] = POLE
    img = np.zeros((h, w, 3), np.float64)
    for cls, col in COLOURS.items():
        img[mask == cls] = col
    img *= city.brightness * np.asarray(city.tint) * rng.uniform(0.85, 1.15)
    img += rng.normal(0, 8, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), mask


def write_example_logs(root: str | Path, frames_per_vehicle: int = 10, test_frames: int = 8,
                       size: tuple[int, int] = (72, 96), seed: int = 0,
                       force: bool = False) -> list[Path]:
    """Two cities with two vehicles each, plus a held-out test folder, under ``root``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    written = []
    jobs = [(c, f"{c.name}/veh-{c.name[-1]}{i}", frames_per_vehicle) for c in CITIES
            for i in (1, 2)]
    jobs += [(c, f"test/{c.name}", test_frames // 2) for c in CITIES]
    for city, rel, count in jobs:
        frames = []
        for i in range(count):
            img, mask = scene(rng, size[0], size[1], city)
            frames.append(LabelledFrame(1_700_000_000_000_000_000 + i * 100_000_000, img, mask))
        path = root / rel / "drive-01.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        vid = rel.split("/")[-1]
        write_vehicle_log(path, frames, vid, "camvid11", chunk_size=64 * 1024, force=force)
        written.append(path)
    return written
