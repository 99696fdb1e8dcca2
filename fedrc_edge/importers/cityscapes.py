"""Cityscapes: leftImg8bit/{train,val}/CITY/*_leftImg8bit.png with
gtFine/{train,val}/CITY/*_gtFine_labelIds.png (labelIds, mapped to train ids on reading).

Default partition: edges are regions of Germany/Switzerland/France grouping the train cities,
vehicles are cities, the val split is the test set (one test folder per val city).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import FedrcError
from . import (
    ImportSummary,
    Partition,
    PartitionSpec,
    Sample,
    explicit_partition,
    read_partition_file,
    write_partition,
)

REGIONS = {
    "west": ("aachen", "bochum", "cologne", "dusseldorf", "krefeld", "monchengladbach"),
    "north": ("bremen", "hamburg", "hanover"),
    "east": ("erfurt", "jena", "weimar"),
    "south": ("darmstadt", "strasbourg", "stuttgart", "tubingen", "ulm", "zurich"),
}
REGION_OF = {c: r for r, cities in REGIONS.items() for c in cities}


def samples(src: Path, split: str) -> list[Sample]:
    found = []
    for img in sorted((src / "leftImg8bit" / split).glob("*/*_leftImg8bit.png")):
        city = img.parent.name
        stem = img.name[: -len("_leftImg8bit.png")]
        mask = src / "gtFine" / split / city / f"{stem}_gtFine_labelIds.png"
        if not mask.is_file():
            raise FedrcError(f"{img}: no label image {mask}")
        found.append(Sample(stem, city, img, mask))
    return found


def import_cityscapes(src: Path, out: Path, partition: Path | None = None,
                      force: bool = False) -> ImportSummary:
    train, val = samples(src, "train"), samples(src, "val")
    if not train:
        raise FedrcError(f"{src}: not a Cityscapes folder (no leftImg8bit/train/*/*.png)")
    spec = read_partition_file(partition) if partition else PartitionSpec()
    part = explicit_partition(spec, train + val)
    if part is None:
        regions = {**REGION_OF, **{str(k): str(v) for k, v in spec.get("regions", {}).items()}}
        vehicles: dict[tuple[str, str], list[Sample]] = {}
        for s in train:
            vehicles.setdefault((f"cityscapes-{regions.get(s.group, s.group)}", s.group),
                                []).append(s)
        test: dict[str, list[Sample]] = {}
        for s in val:
            test.setdefault(s.group, []).append(s)
        part = Partition(vehicles, test)
        part.check(train + val)
    summary = write_partition(part, out, "cityscapes-labelid", force)
    summary["frames"] = len(train) + len(val)
    return summary
