"""`fedrc evaluate`: a checkpoint's segmentation quality on labelled logs."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np
import torch
import torch.nn.functional as F

from ..edge.frames import preprocess, to_tensors
from ..errors import FedrcError
from ..formats.signing import Roster
from ..maths.labels import SPACES, check_compatible, label_space
from ..maths.metrics import HEADLINE, Mean, SegmentationMetrics, Summary, Worst, WorstGroup
from ..models.device import pick_device
from ..models.from_checkpoint import load_checkpoint_model
from ..vehicle_logs.fleet import find_logs
from ..vehicle_logs.limits import DEFAULT_LIMITS, DecodeLimits
from ..vehicle_logs.reader import DEFAULT_TOPICS, Frame, Topics, VehicleLog
from ..vehicle_logs.records import peek_metadata

BATCH = 8


class GroupScores(TypedDict):
    """One test group's (a subfolder's) figures."""

    frames: int
    paper: Summary
    dataset: Summary


class Evaluation(TypedDict):
    """What `evaluate` gives (`fedrc evaluate --json` prints it)."""

    checkpoint: str
    round: int
    frames: int
    skipped: int
    classes: list[str]
    paper: Summary
    dataset: Summary
    confusion: list[list[int]]  # [ground truth][prediction] pixel counts
    groups: NotRequired[dict[str, GroupScores]]  # with by_folder
    worst: NotRequired[Worst]
    confusion_png: NotRequired[str]  # `fedrc evaluate --confusion`


def evaluate(
    checkpoint: str | Path,
    logdirs: Sequence[str | Path],
    space_name: str | None = None,
    device: str = "auto",
    topics: Topics = DEFAULT_TOPICS,
    progress: Callable[[str], None] | None = None,
    limits: DecodeLimits = DEFAULT_LIMITS,
    roster: Roster | None = None,
    by_folder: bool = False,
) -> Evaluation:
    """Score a checkpoint on labelled logs: mIoU, mPrecision, mRecall and mF1 in percent,
    per class and overall, by the paper's per-image mean (Eq. 17) and the dataset-level
    confusion matrix (returned too, [truth][prediction]). The checkpoint's signature is
    verified (a changed byte is refused); with ``roster``, its signer must be registered
    for its id. With ``by_folder``, each immediate subfolder of each log folder (a city or
    a sequence, as the importers' splits are laid out) is scored as its own group too
    (``groups``, by folder name: subfolders of one name under two log folders are one
    group), and ``worst`` names the lowest group per metric and definition."""
    loaded = load_checkpoint_model(checkpoint, roster)
    header, model = loaded.header, loaded.model
    m = header.model
    dev = pick_device(device)
    model.to(dev).eval()
    size = m.input_size
    metrics = SegmentationMetrics(m.num_classes)
    groups: dict[str, SegmentationMetrics] = {}
    skipped = 0
    logs = find_logs(logdirs)
    for lf in logs:
        into = [metrics]
        if by_folder:
            into.append(groups.setdefault(lf.folder_vehicle,
                                          SegmentationMetrics(m.num_classes)))
        name = space_name or peek_metadata(lf.path, limits=limits).get("label_space")
        if name not in SPACES:
            raise FedrcError(f"{lf.path}: label space unknown; pass --label-space")
        space = label_space(name)
        check_compatible(space, m.label_space, f"the masks of {lf.path}",
                         header.provenance.label_space(), training=False)
        log = VehicleLog(lf.path, topics, red_channel_masks=space.red_channel, limits=limits)
        pending: list[Frame] = []
        for frame in log.frames():
            pending.append(frame)
            if len(pending) == BATCH:
                _predict(model, pending, space, size, dev, into)
                pending = []
        if pending:
            _predict(model, pending, space, size, dev, into)
        skipped += log.report.skipped
        if progress:
            progress(str(lf.path))
    if metrics.images == 0:
        raise FedrcError("no labelled frames to evaluate")
    classes = list(SPACES[m.label_space].classes)
    doc = Evaluation(checkpoint=str(checkpoint), round=header.round, frames=metrics.images,
                     skipped=skipped, classes=classes, paper=metrics.paper(),
                     dataset=metrics.dataset(), confusion=metrics.total.tolist())
    if by_folder:
        doc["groups"] = {name: GroupScores(frames=g.images, paper=g.paper(),
                                           dataset=g.dataset())
                         for name, g in sorted(groups.items()) if g.images}
        doc["worst"] = worst_groups(doc["groups"])
    return doc


def worst_groups(groups: dict[str, GroupScores]) -> Worst:
    """Per definition and metric, the group with the lowest value (ties: the first by
    name) and that value; a metric no group defines is left out."""
    out: Worst = {}
    for definition in ("paper", "dataset"):
        out[definition] = {}
        for metric in HEADLINE:
            scored = [(v, name) for name, g in groups.items()
                      if (v := _figure(g, definition, metric)) is not None]
            if scored:
                value, name = min(scored)
                out[definition][metric] = WorstGroup(group=name, value=value)
    return out


def _figure(g: GroupScores, definition: str, metric: Mean) -> float | None:
    return (g["paper"] if definition == "paper" else g["dataset"])[metric]


@torch.no_grad()
def _predict(model: torch.nn.Module, frames: list[Frame], space: Any, size: tuple[int, int],
             dev: torch.device, into: list[SegmentationMetrics]) -> None:
    samples = [preprocess(f.image, f.mask, space, size) for f in frames]
    x, _ = to_tensors(samples)
    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dev.type == "cuda"):
        logits = model(x.to(dev)).float()
    for i, f in enumerate(frames):
        h, w = f.mask.shape
        up = F.interpolate(logits[i:i + 1], size=(h, w), mode="bilinear", align_corners=False)
        # numpy's argmax: first maximum on ties, and far faster than torch's over dim 1
        pred = np.argmax(up[0].cpu().numpy(), axis=0)
        gt = space.lut[f.mask]
        for metrics in into:
            metrics.add(pred, gt)
