"""A Flower client's Gaussian statistics (Eqs. 6-7), from the same exact integer sums as
`fedrc stats`: what a ClientApp puts into its train reply's MetricRecord."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from ..errors import FedrcError
from ..maths.stats import image_moments, image_sums, vehicle_gaussian


def _images(items: Iterable[Any]) -> Iterable[np.ndarray]:
    """H x W x 3 uint8 images from arrays, tensors, or a DataLoader's batches of them (a
    batch is B x H x W x 3; a (batch, labels) pair gives its first element)."""
    for item in items:
        if isinstance(item, tuple | list):
            item = item[0]
        arr = item.numpy() if hasattr(item, "numpy") else np.asarray(item)
        if arr.ndim == 4:
            yield from arr
        else:
            yield arr


def gaussian_metrics(images: Iterable[Any]) -> dict[str, float | int]:
    """``num-examples``, ``fedrc-mean`` and ``fedrc-var``: the client's n images, the mean
    of their means and (1/n^2) the sum of their variances (the paper's mu and delta^2), each
    image's moments from exact integer sums of its 8-bit values."""
    means, variances = [], []
    for img in _images(images):
        if img.dtype != np.uint8:
            raise FedrcError(f"gaussian_metrics takes 8-bit images, got {img.dtype}")
        mean, var = image_moments(image_sums(img))
        means.append(mean)
        variances.append(var)
    g = vehicle_gaussian(means, variances)
    return {"num-examples": g.n, "fedrc-mean": g.mean, "fedrc-var": g.var}
