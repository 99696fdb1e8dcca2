"""Dataset importers: public datasets -> vehicle logs (one folder per edge, one subfolder per
vehicle, plus a held-out ``test`` folder). Image bytes are carried over unchanged."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NotRequired, TypedDict, cast

from ..errors import FedrcError
from ..vehicle_logs.writer import LabelledFrame, write_vehicle_log

FRAME_PERIOD_NS = 33_333_333  # stamps as if recorded at 30 Hz
T0 = 1_700_000_000_000_000_000


class VehicleSpec(TypedDict):
    edge: str
    frames: list[str]


class PartitionSpec(TypedDict, total=False):
    """A partition file (formats/partition.md), as its schema accepted it."""

    vehicles: dict[str, VehicleSpec]  # an explicit partition
    test: list[str]
    vehicles_per_edge: int
    test_frames: int
    val_frames: int
    test_every: int
    regions: dict[str, str]


class ImportSummary(TypedDict):
    """What `fedrc import` wrote: frames per vehicle of each edge and per test group."""

    out: str
    edges: dict[str, dict[str, int]]
    test: dict[str, int]
    val: NotRequired[dict[str, int]]  # with a validation split
    frames: NotRequired[int]


@dataclass(frozen=True)
class Sample:
    """One labelled frame of a dataset: its name, image file and mask file."""

    name: str
    group: str  # sequence, city or town
    image: Path
    mask: Path


@dataclass
class Partition:
    """Where every sample goes: vehicles (edge, vehicle id) and the test set."""

    vehicles: dict[tuple[str, str], list[Sample]]
    test: dict[str, list[Sample]]  # test folder name -> samples
    val: dict[str, list[Sample]] = field(default_factory=dict)  # validation, held out too

    def check(self, samples: Sequence[Sample]) -> None:
        placed = [s.name for v in self.vehicles.values() for s in v]
        placed += [s.name for t in (*self.test.values(), *self.val.values()) for s in t]
        if sorted(placed) != sorted(s.name for s in samples):
            dup = {n for n in placed if placed.count(n) > 1}
            raise FedrcError(f"partition does not place every frame exactly once"
                             f"{' (e.g. ' + sorted(dup)[0] + ' twice)' if dup else ''}")


def read_partition_file(path: Path) -> PartitionSpec:
    """A partition file, validated against its schema (unknown keys refused)."""
    from ..files.config_files import read_checked

    return cast(PartitionSpec, read_checked(path, "partition", "partition"))


def explicit_partition(spec: PartitionSpec, samples: Sequence[Sample]) -> Partition | None:
    """``[vehicles.ID] edge = "...", frames = [...]`` and ``test = [...]`` in a partition file:
    every frame named once."""
    if "vehicles" not in spec:
        return None
    by_name = {s.name: s for s in samples}

    def pick(names: list[str], where: str) -> list[Sample]:
        missing = [n for n in names if n not in by_name]
        if missing:
            raise FedrcError(f"partition {where}: unknown frame {missing[0]!r}")
        return [by_name[n] for n in names]

    vehicles = {}
    for vid, v in spec["vehicles"].items():
        if not isinstance(v, dict) or "edge" not in v or "frames" not in v:
            raise FedrcError(f"partition vehicle {vid!r} needs edge and frames")
        vehicles[(str(v["edge"]), str(vid))] = pick(list(v["frames"]), f"vehicle {vid}")
    test = {"all": pick(list(spec.get("test", [])), "test")} if spec.get("test") else {}
    part = Partition(vehicles, test)
    part.check(samples)
    return part


def chunks(items: list[Sample], count: int) -> list[list[Sample]]:
    """``count`` contiguous chunks of near-equal size."""
    count = max(1, min(count, len(items)))
    size, extra = divmod(len(items), count)
    out, pos = [], 0
    for i in range(count):
        n = size + (1 if i < extra else 0)
        out.append(items[pos:pos + n])
        pos += n
    return out


def stratified_test(groups: dict[str, list[Sample]], total: int, what: str = "test"
                    ) -> dict[str, list[Sample]]:
    """``total`` held-out frames spread over groups in proportion to their sizes (largest
    remainder), each group's picks evenly spaced in time."""
    n = sum(len(v) for v in groups.values())
    if not 0 <= total < n:
        raise FedrcError(f"{what} set of {total} frames does not fit {n} frames")
    quotas = {g: total * len(v) / n for g, v in groups.items()}
    counts = {g: int(q) for g, q in quotas.items()}
    for g in sorted(quotas, key=lambda g: quotas[g] - counts[g], reverse=True)[
            : total - sum(counts.values())]:
        counts[g] += 1
    out = {}
    for g, items in groups.items():
        k = counts[g]
        idx = sorted({int((i + 0.5) * len(items) / k) for i in range(k)}) if k else []
        out[g] = [items[i] for i in idx]
    return out


def write_partition(part: Partition, out: Path, label_space: str, force: bool
                    ) -> ImportSummary:
    """Write one log per vehicle and per test group; returns a summary."""
    out.mkdir(parents=True, exist_ok=True)
    summary = ImportSummary(out=str(out), edges={}, test={})
    for (edge, vid), samples in sorted(part.vehicles.items()):
        path = out / edge / vid / "drive-01.mcap"
        _write(path, samples, vid, label_space, force)
        summary["edges"].setdefault(edge, {})[vid] = len(samples)
    for group, samples in sorted(part.test.items()):
        if samples:
            _write(out / "test" / group / "drive-01.mcap", samples, f"test-{group}",
                   label_space, force)
            summary["test"][group] = len(samples)
    if part.val:
        summary["val"] = {}
        for group, samples in sorted(part.val.items()):
            if samples:
                _write(out / "val" / group / "drive-01.mcap", samples, f"val-{group}",
                       label_space, force)
                summary["val"][group] = len(samples)
    return summary


def _write(path: Path, samples: list[Sample], vid: str, space: str, force: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = (LabelledFrame(T0 + i * FRAME_PERIOD_NS, image_bytes=s.image.read_bytes(),
                            image_format=_fmt(s.image), mask_bytes=s.mask.read_bytes())
              for i, s in enumerate(samples))
    write_vehicle_log(path, frames, vid, space, force=force)


def _fmt(p: Path) -> str:
    return "jpeg" if p.suffix.lower() in (".jpg", ".jpeg") else "png"
