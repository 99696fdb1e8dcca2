"""Frames at the training input size (no torch: the statistics pass uses it too)."""

from __future__ import annotations

import cv2
import numpy as np


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An image as the model takes it: RGB (mono replicated), bilinear to ``size`` (H, W)."""
    h, w = size
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return cv2.resize(np.ascontiguousarray(image), (w, h), interpolation=cv2.INTER_LINEAR)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Raw mask values, nearest-neighbour to ``size``: a label lookup before or after it
    gives the same pixels, so masks can be resized before their label space is known."""
    h, w = size
    return cv2.resize(np.ascontiguousarray(mask), (w, h), interpolation=cv2.INTER_NEAREST)
