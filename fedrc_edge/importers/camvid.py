"""CamVid (SegNet release): train/val/test + *annot folders, 701 frames, camvid11 labels.

Default partition: edges are the video sequences (0001TP, 0006R0, 0016E5, Seq05VD), vehicles
are contiguous chunks of a sequence, and a test set of 101 frames is stratified over the
sequences (the paper holds out 101 of 701 frames).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import FedrcError
from . import (
    ImportSummary,
    Partition,
    PartitionSpec,
    Sample,
    chunks,
    explicit_partition,
    read_partition_file,
    stratified_test,
    write_partition,
)

SPLITS = ("train", "val", "test")


def samples(src: Path) -> list[Sample]:
    found = []
    for split in SPLITS:
        img_dir, ann_dir = src / split, src / f"{split}annot"
        if not img_dir.is_dir():
            continue
        for img in sorted(img_dir.glob("*.png")):
            mask = ann_dir / img.name
            if not mask.is_file():
                raise FedrcError(f"{img}: no label image {mask}")
            found.append(Sample(img.stem, img.stem.split("_")[0], img, mask))
    if not found:
        raise FedrcError(f"{src}: not a CamVid folder (no train/, val/ or test/ with PNGs)")
    return sorted(found, key=lambda s: s.name)


def default_partition(all_samples: list[Sample], vehicles_per_edge: int = 3,
                      test_frames: int = 101, val_frames: int = 0) -> Partition:
    """Test frames stratified over the sequences from all frames (the same with or without
    a validation split); then, with ``val_frames``, validation frames stratified the same
    way from the rest; the rest in contiguous chunks, one a vehicle."""
    groups: dict[str, list[Sample]] = {}
    for s in all_samples:
        groups.setdefault(s.group, []).append(s)
    test = stratified_test(groups, test_frames)
    train = {seq: [s for s in items if s not in test[seq]] for seq, items in groups.items()}
    val = stratified_test(train, val_frames, "validation") if val_frames else {}
    vehicles = {}
    for seq, items in train.items():
        held = {s.name for s in val.get(seq, [])}
        rest = [s for s in items if s.name not in held]
        for i, chunk in enumerate(chunks(rest, vehicles_per_edge), start=1):
            vehicles[(f"camvid-{seq}", f"{seq}-v{i}")] = chunk
    part = Partition(vehicles, test, val)
    part.check(all_samples)
    return part


def import_camvid(src: Path, out: Path, partition: Path | None = None,
                  force: bool = False, val_frames: int | None = None) -> ImportSummary:
    """``val_frames`` (else the partition file's, else none): a validation split held out
    of the training frames, one subfolder a sequence under ``val/``."""
    all_samples = samples(src)
    spec = read_partition_file(partition) if partition else PartitionSpec()
    val = val_frames if val_frames is not None else int(spec.get("val_frames", 0))
    part = explicit_partition(spec, all_samples) or default_partition(
        all_samples, int(spec.get("vehicles_per_edge", 3)), int(spec.get("test_frames", 101)),
        val)
    summary = write_partition(part, out, "camvid11", force)
    summary["frames"] = len(all_samples)
    return summary
