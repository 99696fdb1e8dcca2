"""CARLA: SRC/TOWN/EPISODE/rgb/NAME.png with SRC/TOWN/EPISODE/semantic/NAME.png, where the
semantic frames are CARLA's raw output (the tag in the red channel, CARLA >= 0.9.14 tags).

Default partition: edges are towns, vehicles are episodes (one ego vehicle each), and every
10th frame of each town is held out for the test set.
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

TEST_EVERY = 10


def samples(src: Path) -> list[Sample]:
    found = []
    for rgb in sorted(src.glob("*/*/rgb/*.png")) + sorted(src.glob("*/*/rgb/*.jpg")):
        episode, town = rgb.parent.parent.name, rgb.parent.parent.parent.name
        mask = rgb.parent.parent / "semantic" / f"{rgb.stem}.png"
        if not mask.is_file():
            raise FedrcError(f"{rgb}: no semantic frame {mask}")
        found.append(Sample(f"{town}/{episode}/{rgb.stem}", town, rgb, mask))
    if not found:
        raise FedrcError(f"{src}: not a CARLA folder (no TOWN/EPISODE/rgb/*.png)")
    return found


def import_carla(src: Path, out: Path, partition: Path | None = None,
                 force: bool = False) -> ImportSummary:
    all_samples = samples(src)
    spec = read_partition_file(partition) if partition else PartitionSpec()
    part = explicit_partition(spec, all_samples)
    if part is None:
        every = int(spec.get("test_every", TEST_EVERY))
        vehicles: dict[tuple[str, str], list[Sample]] = {}
        test: dict[str, list[Sample]] = {}
        counters: dict[str, int] = {}
        for s in all_samples:
            i = counters.get(s.group, 0)
            counters[s.group] = i + 1
            if every > 0 and i % every == every - 1:
                test.setdefault(s.group, []).append(s)
            else:
                episode = s.name.split("/")[1]
                vehicles.setdefault((f"carla-{s.group}", f"{s.group}-{episode}"), []).append(s)
        part = Partition(vehicles, test)
        part.check(all_samples)
    summary = write_partition(part, out, "carla", force)
    summary["frames"] = len(all_samples)
    return summary
