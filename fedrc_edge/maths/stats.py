"""Gaussian image statistics of FedRC (paper Eqs. 6-9).

Per image, the statistics come from exact integer sums S1 = sum(x), S2 = sum(x^2) over all
L = 3*W*H 8-bit values; mean and variance are then rounded once, from exact rationals, to
float64. Datasets are pooled with one rule for vehicles, edges and the cloud.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import TypedDict

import numpy as np

from ..errors import FedrcError

# float64 holds every integer below 2**53 exactly; OpenCV's uint8 norms accumulate in integer
# blocks and sum the blocks in float64, so the sums below are exact while L * 255**2 < 2**53.
_EXACT_LIMIT = 2**53 // (255 * 255)


@dataclass(frozen=True)
class ImageSums:
    """Exact integer sums of one image's 8-bit values: L values, their sum and square sum."""

    count: int
    s1: int
    s2: int


class GaussianDoc(TypedDict):
    """A Gaussian as files record it."""

    n: int
    mean: float
    var: float


@dataclass(frozen=True)
class Gaussian:
    """A dataset's Gaussian tuple (n, mean, var): n images, mean and variance (paper notation
    mu and delta^2)."""

    n: int
    mean: float
    var: float

    def to_json(self) -> GaussianDoc:
        return GaussianDoc(n=self.n, mean=self.mean, var=self.var)

    @staticmethod
    def from_json(obj: Mapping[str, object], what: str = "stats") -> Gaussian:
        try:
            n, mean, var = obj["n"], obj["mean"], obj["var"]
        except (KeyError, TypeError) as exc:
            raise FedrcError(f"{what}: needs n, mean and var") from exc
        if not isinstance(n, int) or isinstance(n, bool):
            raise FedrcError(f"{what}: n must be an integer")
        if not isinstance(mean, (int, float)) or not isinstance(var, (int, float)):
            raise FedrcError(f"{what}: mean and var must be numbers")
        return validate(Gaussian(n, float(mean), float(var)), what)


def as_rgb(image: np.ndarray) -> np.ndarray:
    """The H x W x 3 uint8 view the statistics are defined on: alpha dropped, mono replicated.

    Channel order does not change the statistics, so BGR input needs no swap.
    """
    if image.dtype != np.uint8:
        raise FedrcError(f"image must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] in (1, 3):
        return image
    if image.ndim == 3 and image.shape[2] == 4:
        return image[:, :, :3]
    raise FedrcError(f"image must be H x W, H x W x 3 or H x W x 4, got shape {image.shape}")


def image_sums(image: np.ndarray) -> ImageSums:
    """Exact S1, S2 and L of an image (mono counts 3 times, alpha is ignored)."""
    img = as_rgb(image)
    h, w = img.shape[:2]
    channels = 1 if img.ndim == 2 else img.shape[2]
    replicate = 3 // channels
    values = h * w * channels
    if values == 0:
        raise FedrcError("image has no pixels")
    if values < _EXACT_LIMIT:
        import cv2  # here, not at the top: merge and the cloud import this module, not cv2

        arr = np.ascontiguousarray(img)
        s1 = int(sum(cv2.sumElems(arr)))
        s2 = int(cv2.norm(arr, cv2.NORM_L2SQR))
    else:  # beyond float64's exact range: an integer histogram is exact at any size
        hist = np.bincount(img.reshape(-1), minlength=256).astype(object)
        levels = np.arange(256, dtype=object)
        s1 = int((hist * levels).sum())
        s2 = int((hist * levels * levels).sum())
    return ImageSums(values * replicate, s1 * replicate, s2 * replicate)


def image_moments(sums: ImageSums) -> tuple[float, float]:
    """(mu_i, delta^2_i) of Eq. 6 from exact sums, each rounded once to float64."""
    big_l = sums.count
    if big_l < 2:
        raise FedrcError("an image needs at least 2 values for a variance")
    mean = Fraction(sums.s1, big_l)
    var = Fraction(big_l * sums.s2 - sums.s1 * sums.s1, big_l * (big_l - 1))
    return float(mean), float(var)


def vehicle_gaussian(means: Sequence[float], variances: Sequence[float]) -> Gaussian:
    """Eq. 7: n images, mu = (1/n) sum mu_i, delta^2 = (1/n^2) sum delta^2_i."""
    n = len(means)
    if n == 0 or n != len(variances):
        raise FedrcError("a vehicle dataset needs at least one image")
    return validate(Gaussian(n, math.fsum(means) / n, math.fsum(variances) / (n * n)))


def pool(children: Iterable[Gaussian]) -> Gaussian:
    """Eqs. 8-9: n = sum n_k, mu = (1/n) sum n_k mu_k, delta^2 = (1/n^2) sum n_k^2 delta^2_k.

    The same rule pools vehicles into an edge and edges into the cloud; it is associative.
    """
    kids = [validate(c, "child") for c in children]
    if not kids:
        raise FedrcError("pooling needs at least one child")
    n = sum(k.n for k in kids)
    mean = math.fsum(k.n * k.mean for k in kids) / n
    # (n_k / n)^2 * var_k rather than n_k^2 * var_k / n^2: the same value without overflow
    var = math.fsum((k.n / n) ** 2 * k.var for k in kids)
    return validate(Gaussian(n, mean, var), "pooled")


def validate(g: Gaussian, what: str = "stats") -> Gaussian:
    """Reject tuples that would give NaN or infinite weights downstream."""
    if g.n <= 0:
        raise FedrcError(f"{what}: n must be positive, got {g.n}")
    if not (math.isfinite(g.mean) and math.isfinite(g.var)):
        raise FedrcError(f"{what}: mean and var must be finite, got {g.mean}, {g.var}")
    if g.var <= 0:
        raise FedrcError(f"{what}: variance must be positive, got {g.var}")
    return g
