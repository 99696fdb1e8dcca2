"""Segmentation metrics in two definitions, kept apart by name.

- ``paper``: the paper's Eq. 17. Per class, the mean over test images of the per-image ratios
  TP/(TP+FP+FN), TP/(TP+FP), TP/(TP+FN); an image whose denominator is 0 for a class is
  skipped for that class. F1_c = 2 Pre_c Rec_c / (Pre_c + Rec_c) from those means.
- ``dataset``: the standard figures from one confusion matrix over all pixels (as
  cityscapesScripts computes IoU); F1_c = 2TP / (2TP + FP + FN).
Means run over the classes where the figure is defined, and say how many they cover
(``covers``). A class that is in the ground truth but never predicted over the test set has
no defined precision (0/0); it counts precision 0, and so F1 0, in both definitions, as its
IoU and recall already count 0: leaving it out would raise mPrecision and mF1 exactly for a
model that never predicts the hard classes. The literal reading (such classes left out) is
kept as ``mPrecision_literal`` and ``mF1_literal``. Values are in percent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, TypedDict

import numpy as np

from .labels import IGNORE

Mean = Literal["mIoU", "mPrecision", "mRecall", "mF1", "mPrecision_literal", "mF1_literal"]
HEADLINE: tuple[Mean, ...] = ("mIoU", "mPrecision", "mRecall", "mF1")
MEANS: tuple[Mean, ...] = (*HEADLINE, "mPrecision_literal", "mF1_literal")


class PerClass(TypedDict):
    """Each class's figure, in percent; None where it is not defined."""

    IoU: list[float | None]
    Precision: list[float | None]
    Recall: list[float | None]
    F1: list[float | None]


class Summary(TypedDict):
    """One definition's means (None where no class defines them), how many classes each
    mean covers, and the figures per class."""

    mIoU: float | None
    mPrecision: float | None
    mRecall: float | None
    mF1: float | None
    mPrecision_literal: float | None
    mF1_literal: float | None
    covers: dict[str, int]
    per_class: PerClass


class WorstGroup(TypedDict):
    """The test group with the lowest value of one metric, and the value."""

    group: str
    value: float


Worst = dict[str, dict[str, WorstGroup]]  # definition -> metric -> the lowest group


def confusion(pred: np.ndarray, gt: np.ndarray, num_classes: int) -> np.ndarray:
    """C x C counts, rows ground truth, columns prediction; ignore pixels left out."""
    valid = gt != IGNORE
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ")
    g = gt[valid].astype(np.int64)
    p = pred[valid].astype(np.int64)
    if g.size and (g.max() >= num_classes or p.max() >= num_classes or p.min() < 0):
        raise ValueError("class id out of range")
    return np.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(
        num_classes, num_classes)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.full(num.shape, np.nan)
    ok = den > 0
    out[ok] = num[ok] / den[ok]
    return out


def _mean(values: np.ndarray) -> float | None:
    ok = ~np.isnan(values)
    return float(values[ok].mean() * 100) if ok.any() else None


def _pct(values: np.ndarray) -> list[float | None]:
    return [None if np.isnan(v) else float(v * 100) for v in values]


@dataclass
class SegmentationMetrics:
    """Accumulates images one at a time; memory is O(C^2)."""

    num_classes: int
    total: np.ndarray = field(init=False)
    sums: dict[str, np.ndarray] = field(init=False)
    counts: dict[str, np.ndarray] = field(init=False)
    images: int = 0

    def __post_init__(self) -> None:
        c = self.num_classes
        self.total = np.zeros((c, c), dtype=np.int64)
        self.sums = {k: np.zeros(c) for k in ("iou", "precision", "recall")}
        self.counts = {k: np.zeros(c, dtype=np.int64) for k in ("iou", "precision", "recall")}

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        cm = confusion(pred, gt, self.num_classes)
        self.total += cm
        tp = np.diag(cm).astype(np.float64)
        fp = cm.sum(axis=0) - tp
        fn = cm.sum(axis=1) - tp
        for key, den in (("iou", tp + fp + fn), ("precision", tp + fp), ("recall", tp + fn)):
            ok = den > 0
            self.sums[key][ok] += tp[ok] / den[ok]
            self.counts[key][ok] += 1
        self.images += 1

    def missed(self) -> np.ndarray:
        """Classes in the ground truth that were never predicted (precision 0/0)."""
        return (self.total.sum(axis=1) > 0) & (self.total.sum(axis=0) == 0)

    def paper(self) -> Summary:
        per = {k: _ratio(self.sums[k], self.counts[k].astype(np.float64)) for k in self.sums}
        literal = per["precision"]
        pre = np.where(self.missed(), 0.0, literal)
        return _summary(per["iou"], pre, per["recall"], _f1(pre, per["recall"]), literal,
                        _f1(literal, per["recall"]))

    def dataset(self) -> Summary:
        cm = self.total
        tp = np.diag(cm).astype(np.float64)
        fp = cm.sum(axis=0) - tp
        fn = cm.sum(axis=1) - tp
        literal = _ratio(tp, tp + fp)
        pre = np.where(self.missed(), 0.0, literal)
        f1 = _ratio(2 * tp, 2 * tp + fp + fn)
        # 2TP/(2TP+FP+FN) is defined (0) for a never-predicted class: its literal is itself
        return _summary(_ratio(tp, tp + fp + fn), pre, _ratio(tp, tp + fn), f1, literal, f1)


def _f1(pre: np.ndarray, rec: np.ndarray) -> np.ndarray:
    """2PR/(P+R) where both are defined; 0 where both are 0."""
    f1 = np.full(pre.shape, np.nan)
    both = ~np.isnan(pre) & ~np.isnan(rec)
    s = pre + rec
    f1[both] = np.where(s[both] > 0, 2 * pre[both] * rec[both] / np.where(
        s[both] > 0, s[both], 1), 0.0)
    return f1


def _summary(iou: np.ndarray, pre: np.ndarray, rec: np.ndarray, f1: np.ndarray,
             pre_literal: np.ndarray, f1_literal: np.ndarray) -> Summary:
    means = {"mIoU": iou, "mPrecision": pre, "mRecall": rec, "mF1": f1,
             "mPrecision_literal": pre_literal, "mF1_literal": f1_literal}
    return Summary(
        mIoU=_mean(iou), mPrecision=_mean(pre), mRecall=_mean(rec), mF1=_mean(f1),
        mPrecision_literal=_mean(pre_literal), mF1_literal=_mean(f1_literal),
        covers={k: int((~np.isnan(v)).sum()) for k, v in means.items()},
        per_class=PerClass(IoU=_pct(iou), Precision=_pct(pre), Recall=_pct(rec),
                           F1=_pct(f1)))
