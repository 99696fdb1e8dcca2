"""The experiment layer's typed records: the experiment file and its ``[[strategy]]``
entries, a run and its rounds' keys, a row of ``metrics.csv`` and a run's newest confusion
matrix (formats/experiment.md). Each is a frozen dataclass parsed once, after the schema
(`simulation.load_experiment` validates first), and written back through one ``to_json``
(or ``to_csv``), as the checkpoint header is: optional fields are ``None`` when absent and
left out when written; defaults live here, in the fields, and nowhere else. The report's
tables are records too (`Report` and what it holds). Pure: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, TypedDict

from ..errors import FedrcError, UsageError
from ..maths.convergence import Reached
from ..maths.metrics import HEADLINE, MEANS
from ..maths.stats import GaussianDoc
from ..strategies import Strategy, make_strategy
from ..strategies.robust import RobustRule, robust_from_json
from .attacks import Attack

if TYPE_CHECKING:
    from ..codecs import Codec
    from ..vehicle_logs.fleet import VehicleDoc

METRICS = HEADLINE
LITERAL = MEANS[len(HEADLINE):]  # never-predicted classes left out
SCORES = MEANS
COLUMNS = ("run", "strategy", "seed", "round", "definition", *SCORES, "covers",
           "seconds", "group",  # group: a test subfolder (a city, a sequence); "" the whole set
           "bytes_up", "bytes_down")  # the round's bytes: all edges' contributions, downloads
DEFINITIONS = ("paper", "dataset")

# the keys of a [[strategy]] entry that are not the algorithm's parameters
ENTRY_KEYS = ("name", "weighting", "label", "tiers", "seeds", "rounds", "robust", "attack",
              "max_update_ratio", "compress")


@dataclass(frozen=True)
class RobustSpec:
    """A ``robust`` table: the rule, the parameters given (sorted by name, so that two
    tables compare equal whatever their keys' order) and the tiers it acts at. Compared by
    value (an attacked run finds its honest twin by it)."""

    rule: str
    params: tuple[tuple[str, float], ...] = ()
    tiers: str = "cloud"

    @staticmethod
    def from_json(obj: Mapping[str, Any], where: str) -> RobustSpec:
        spec = RobustSpec(str(obj["rule"]), tuple(sorted((k, v) for k, v in obj.items()
                                                         if k not in ("rule", "tiers"))),
                          str(obj.get("tiers", "cloud")))
        spec.make(where)  # a bad parameter is refused when the file is read
        return spec

    def make(self, where: str) -> RobustRule | None:
        try:
            return robust_from_json({"rule": self.rule, **dict(self.params)})
        except UsageError as exc:
            raise FedrcError(f"{where}: robust: {exc}") from exc

    def to_json(self) -> dict[str, object]:
        return {"rule": self.rule, **dict(self.params), "tiers": self.tiers}


@dataclass(frozen=True)
class StrategyEntry:
    """One ``[[strategy]]`` entry: an algorithm and its parameters, and what the entry may
    override of the file (seeds, rounds, robust rule, update screen) or add (a label, an
    attack)."""

    name: str
    params: tuple[tuple[str, float | str], ...] = ()  # the algorithm's and weighting's, sorted
    weighting: str | None = None
    label: str | None = None
    tiers: str | None = None
    seeds: tuple[int, ...] | None = None
    rounds: int | None = None
    robust: RobustSpec | None = None
    attack: Attack | None = None
    max_update_ratio: float | None = None
    compress: str | None = None  # the entry's codec (NAME[:PARAMS]; else the file's)

    @staticmethod
    def from_json(obj: Mapping[str, Any]) -> StrategyEntry:
        name = str(obj["name"])
        where = f"[[strategy]] {name!r}"
        attack = obj.get("attack")
        entry = StrategyEntry(
            name, tuple(sorted((k, v) for k, v in obj.items() if k not in ENTRY_KEYS)),
            _opt(str, obj.get("weighting")), _opt(str, obj.get("label")),
            _opt(str, obj.get("tiers")),
            None if "seeds" not in obj else tuple(int(s) for s in obj["seeds"]),
            _opt(int, obj.get("rounds")),
            RobustSpec.from_json(obj["robust"], where) if obj.get("robust") else None,
            Attack.from_json(attack) if attack else None,
            _opt(float, obj.get("max_update_ratio")), _opt(str, obj.get("compress")))
        entry.strategy()  # an unknown algorithm or a bad parameter: refused at once
        if entry.compress is not None:
            entry_codec(entry.compress, where)
        return entry

    def strategy(self) -> Strategy:
        """The entry's algorithm (a bad value in a file is bad input, not wrong use)."""
        try:
            return make_strategy(self.name, self.weighting, dict(self.params), self.tiers)
        except UsageError as exc:
            raise FedrcError(f"[[strategy]] {self.name!r}: {exc}") from exc

    def without_attack(self) -> StrategyEntry:
        """The entry but for its attack, its label and its seeds: an attacked run's honest
        twin has this same entry."""
        return replace(self, attack=None, label=None, seeds=None)

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {"name": self.name, **dict(self.params)}
        for key in ("weighting", "label", "tiers", "rounds", "max_update_ratio", "compress"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.seeds is not None:
            out["seeds"] = list(self.seeds)
        if self.robust is not None:
            out["robust"] = self.robust.to_json()
        if self.attack is not None:
            out["attack"] = self.attack.to_json()
        return out


@dataclass(frozen=True)
class ExperimentFile:
    """An experiment file (formats/experiment.md), its defaults filled in."""

    logs: str
    out: str
    strategy: tuple[StrategyEntry, ...]
    test: str | None = None  # None: LOGS/test
    model: str = "deeplabv3plus-tiny"
    label_space: str = "camvid11"
    input_size: tuple[int, int] = (64, 96)
    backbone_weights: str | None = None
    rounds: int = 10
    seeds: tuple[int, ...] = (0,)
    local_epochs: int | None = None
    local_steps: int | None = None
    edge_rounds: int = 1
    batch_size: int = 8
    lr: float = 3e-4
    weight_decay: float = 1e-4
    optimizer: str = "adam"
    flip: bool = False
    crop: bool = False
    device: str = "auto"
    keep: str = "globals"
    executor: str = "local"
    ray_address: str | None = None
    robust: RobustSpec | None = None
    max_update_ratio: float = 10.0
    compress: str = "none"  # every entry's codec unless it names its own

    @staticmethod
    def from_json(obj: Mapping[str, Any]) -> ExperimentFile:
        """The record of a document the schema accepted."""
        plain = {k: v for k, v in obj.items()
                 if k not in ("strategy", "input_size", "seeds", "robust")}
        size = obj.get("input_size", ExperimentFile.input_size)
        return ExperimentFile(
            **plain, strategy=tuple(StrategyEntry.from_json(s) for s in obj["strategy"]),
            input_size=(int(size[0]), int(size[1])),
            seeds=tuple(int(s) for s in obj.get("seeds", ExperimentFile.seeds)),
            robust=RobustSpec.from_json(obj["robust"], "robust") if obj.get("robust")
            else None)

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {}
        for f in self.__dataclass_fields__:
            value = getattr(self, f)
            if value is None:
                continue
            if f == "strategy":
                value = [s.to_json() for s in self.strategy]
            elif f == "robust":
                value = value.to_json()
            elif isinstance(value, tuple):
                value = list(value)
            out[f] = value
        return out

    def runs(self) -> list[Run]:
        """One run per strategy entry and seed; an entry's seeds and rounds may override the
        file's (a longer horizon for the algorithms the comparison turns on)."""
        return [Run(entry.label or _codec_label(entry.strategy().label(), self.codec(entry)),
                    entry, seed, entry.rounds if entry.rounds is not None else self.rounds)
                for entry in self.strategy for seed in (entry.seeds or self.seeds)]

    def codec(self, entry: StrategyEntry) -> Codec:
        """The entry's codec (its own, else the file's)."""
        return entry_codec(entry.compress or self.compress, f"[[strategy]] {entry.name!r}")

    def rules(self, entry: StrategyEntry) -> RunRules:
        """The entry's robust rule, update screen and attack (else the file's)."""
        spec = entry.robust or self.robust
        where = f"[[strategy]] {entry.name!r}"
        return RunRules(spec.make(where) if spec else None,
                        spec.tiers if spec else "cloud",
                        entry.max_update_ratio if entry.max_update_ratio is not None
                        else self.max_update_ratio, entry.attack)


def entry_codec(text: str, where: str) -> Codec:
    """A ``compress`` value of an experiment file (bad: bad input, exit 3)."""
    from ..codecs import parse_codec

    try:
        return parse_codec(text)
    except UsageError as exc:
        raise FedrcError(f"{where}: compress: {exc}") from exc


def _codec_label(label: str, c: Codec) -> str:
    """A run's label with its codec when it has one (``FedRC [int8:block=256]``)."""
    return label if c.name == "none" else f"{label} [{c.text()}]"


def _opt(kind: type, value: Any) -> Any:
    return None if value is None else kind(value)


@dataclass(frozen=True)
class Run:
    """One run of an experiment: an entry at one seed, for its rounds."""

    label: str  # e.g. "fedprox(0.005)"
    entry: StrategyEntry
    seed: int
    rounds: int  # this entry's ``rounds``, else the file's

    @property
    def dirname(self) -> str:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.label)
        return f"{safe}-seed{self.seed}"

    def key(self, rnd: int) -> RoundKey:
        return RoundKey(self.dirname, rnd)


class RoundKey(NamedTuple):
    """A run's round, as ``metrics.csv`` keys it: the run's folder name and the round."""

    run: str
    round: int


@dataclass(frozen=True)
class RunRules:
    """How one run's rounds aggregate beyond its strategy: its robust rule and at which
    tiers, its update screen, and the edges that lie (robustness experiments)."""

    robust: RobustRule | None = None
    robust_tiers: str = "cloud"
    max_update_ratio: float = 10.0
    attack: Attack | None = None

    def at(self, tier: str) -> RobustRule | None:
        return self.robust if self.robust_tiers in (tier, "both") else None


@dataclass(frozen=True)
class Scores:
    """The six scores of one evaluation by one definition, in percent; a score the
    evaluation could not give is ``None`` (an empty cell of ``metrics.csv``)."""

    mIoU: float | None = None
    mPrecision: float | None = None
    mRecall: float | None = None
    mF1: float | None = None
    mPrecision_literal: float | None = None
    mF1_literal: float | None = None

    @staticmethod
    def of(values: Mapping[str, float | None]) -> Scores:
        def number(m: str) -> float | None:
            v = values.get(m)
            return None if v is None else float(v)

        return Scores(*(number(m) for m in SCORES))

    def value(self, metric: str) -> float:
        """A score as a number: NaN where there is none (for the report's means)."""
        v: float | None = getattr(self, metric)
        return math.nan if v is None else v


@dataclass(frozen=True)
class MetricsRow:
    """One row of ``metrics.csv``: a run's round scored by one definition on the whole
    test set (``group`` "") or one of its subfolders."""

    run: str
    strategy: str
    seed: int
    round: int
    definition: str
    scores: Scores = Scores()
    covers: str = ""
    seconds: float | None = None
    group: str = ""
    bytes_up: int | None = None  # the edges' contributions of the round, in bytes
    bytes_down: int | None = None  # what the edges downloaded to start the round

    @property
    def key(self) -> RoundKey:
        return RoundKey(self.run, self.round)

    def value(self, metric: str) -> float:
        return self.scores.value(metric)

    @staticmethod
    def from_csv(cells: Mapping[str, str | None]) -> MetricsRow:
        """A row as ``csv.DictReader`` gives it; tables written before ``group`` and
        ``seconds`` existed read as the whole set and no time."""
        scores: dict[str, float | None] = {
            m: None if cells.get(m) in (None, "", "None") else float(str(cells[m]))
            for m in SCORES}
        seconds = cells.get("seconds")
        up, down = cells.get("bytes_up"), cells.get("bytes_down")
        return MetricsRow(str(cells["run"]), str(cells["strategy"]), int(str(cells["seed"])),
                          int(str(cells["round"])), str(cells["definition"]),
                          Scores.of(scores), cells.get("covers") or "",
                          float(seconds) if seconds else None, cells.get("group") or "",
                          int(up) if up else None, int(down) if down else None)

    def to_csv(self) -> dict[str, str]:
        """The row's cells as written (scores as Python writes a float, seconds to 0.01)."""
        out = {c: str(getattr(self, c)) for c in ("run", "strategy", "seed", "round",
                                                   "definition", "covers", "group")}
        for m in SCORES:
            v = getattr(self.scores, m)
            out[m] = "" if v is None else str(v)
        out["seconds"] = "" if self.seconds is None else f"{self.seconds:.2f}"
        out["bytes_up"] = "" if self.bytes_up is None else str(self.bytes_up)
        out["bytes_down"] = "" if self.bytes_down is None else str(self.bytes_down)
        return out


@dataclass(frozen=True)
class Confusion:
    """A run's newest confusion matrix (``confusion.json``: run -> this)."""

    strategy: str
    round: int
    classes: tuple[str, ...]
    matrix: tuple[tuple[int, ...], ...] = field(repr=False)

    @staticmethod
    def from_json(obj: Mapping[str, Any]) -> Confusion:
        return Confusion(str(obj["strategy"]), int(obj["round"]),
                         tuple(str(c) for c in obj["classes"]),
                         tuple(tuple(int(v) for v in row) for row in obj["matrix"]))

    def to_json(self) -> dict[str, object]:
        return {"strategy": self.strategy, "round": self.round,
                "classes": list(self.classes), "matrix": [list(r) for r in self.matrix]}


class EdgeView(TypedDict):
    """An edge in ``stats.json``: its Gaussian and its vehicles' (`fedrc stats`'s)."""

    id: str
    edge: GaussianDoc
    vehicles: list[VehicleDoc]


class CloudChild(GaussianDoc):
    """An edge as the cloud weighs it, in ``stats.json``."""

    id: str
    distance: float
    weight: float
    proportion: float


class CloudView(GaussianDoc):
    edges: list[CloudChild]


class StatsView(TypedDict):
    """``stats.json``: the data as the paper's Fig. 6 shows it, vehicles to cloud."""

    edges: list[EdgeView]
    cloud: CloudView


# -- the report's tables (`report.write_report`; report.json is `Report.to_json`) --------

@dataclass(frozen=True)
class MeanStd:
    mean: float
    std: float

    def to_json(self) -> dict[str, float]:
        return {"mean": self.mean, "std": self.std}


@dataclass(frozen=True)
class FinalRow:
    """One algorithm's scores at one round, over its seeds."""

    scores: dict[str, MeanStd]  # every metric of SCORES
    seeds: int
    round: int
    covers: tuple[str, ...]

    def to_json(self) -> dict[str, object]:
        return {**{m: s.to_json() for m, s in self.scores.items()}, "seeds": self.seeds,
                "round": self.round, "covers": list(self.covers)}


FinalTable = dict[str, FinalRow]  # algorithm -> its row


@dataclass(frozen=True)
class TargetResult:
    """One metric's target and every algorithm's rounds to it."""

    target: float
    rounds: dict[str, Reached]
    fedrc_reduction: float | None

    def to_json(self) -> dict[str, object]:
        return {"target": self.target, "fedrc_reduction": self.fedrc_reduction,
                "rounds": {k: v.to_json() for k, v in self.rounds.items()}}


@dataclass(frozen=True)
class RoundsToTarget:
    horizon: int
    plateau: int | None
    metrics: dict[str, TargetResult]

    def to_json(self) -> dict[str, object]:
        return {"horizon": self.horizon, "plateau": self.plateau,
                **{m: r.to_json() for m, r in self.metrics.items()}}


def _rtt_json(rtt: RoundsToTarget | None) -> dict[str, object]:
    return {} if rtt is None else rtt.to_json()


@dataclass(frozen=True)
class SensitivityRow:
    """FedRC's reduction at one target fraction and hold."""

    target: float
    hold: int
    value: float
    fedavg: Reached
    fedrc: Reached
    reduction: float | None

    def to_json(self) -> dict[str, object]:
        return {"target": self.target, "hold": self.hold, "value": self.value,
                "fedavg": self.fedavg.to_json(), "fedrc": self.fedrc.to_json(),
                "reduction": self.reduction}


@dataclass(frozen=True)
class Composition:
    """A server rule's final row with its own weighting and with FedRC's."""

    rule: str
    default: FinalRow
    composed: FinalRow

    def to_json(self) -> dict[str, object]:
        return {"rule": self.rule, "round": self.composed.round,
                "default": self.default.to_json(), "composed": self.composed.to_json()}


@dataclass(frozen=True)
class ParetoPoint:
    """One algorithm: rounds to target per seed (None: not reached by the horizon, counted
    at the horizon in the mean and the range, so those are lower bounds), and its worst
    group's mIoU at the horizon per seed."""

    strategy: str
    rounds: dict[int, int | None]
    worst: dict[int, float]
    horizon: int
    front: bool = False

    def x(self) -> list[int]:
        return [self.horizon if r is None else r for r in self.rounds.values()]

    @property
    def censored(self) -> int:
        return sum(r is None for r in self.rounds.values())

    def to_json(self) -> dict[str, object]:
        return {"strategy": self.strategy, "rounds_to_target": self.rounds,
                "worst_group_miou": self.worst, "horizon": self.horizon, "front": self.front}


@dataclass(frozen=True)
class GroupTables:
    """Each test group's final table, and the worst group's final table and curve."""

    groups: dict[str, FinalTable]
    worst_final: FinalTable
    worst_rtt: RoundsToTarget | None
    pareto: tuple[ParetoPoint, ...] = ()  # rounds to target against the worst group
    pareto_png: str | None = None


@dataclass(frozen=True)
class BytesRow:
    """One algorithm's bytes (``bytes_up`` and ``bytes_down`` of metrics.csv): per round,
    the mean over its seeds and rounds within the horizon; to target, each seed's bytes
    up to its round to target on mIoU (None: censored), and their median (None: the
    median seed is censored)."""

    strategy: str
    up_per_round: float
    down_per_round: float
    total: float  # the mean over seeds of all the horizon's rounds, up and down
    by_seed: dict[int, int | None]
    to_target: float | None

    def to_json(self) -> dict[str, object]:
        return {"strategy": self.strategy, "up_per_round": self.up_per_round,
                "down_per_round": self.down_per_round, "total": self.total,
                "to_target_by_seed": {str(k): v for k, v in self.by_seed.items()},
                "to_target": self.to_target}


@dataclass(frozen=True)
class DefinitionReport:
    """The report's tables by one metric definition (paper or dataset)."""

    rounds_to_target: RoundsToTarget | None
    final: FinalTable
    curves_png: str
    compositions: tuple[Composition, ...]
    final_at_shortest: FinalTable | None  # where some algorithms ran fewer rounds
    sensitivity: tuple[SensitivityRow, ...]
    groups: GroupTables | None
    bytes: tuple[BytesRow, ...] = ()  # where metrics.csv has bytes

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "rounds_to_target": _rtt_json(self.rounds_to_target),
            "final": _table_json(self.final), "curves_png": self.curves_png,
            "compositions": [c.to_json() for c in self.compositions],
            "bytes": [b.to_json() for b in self.bytes]}
        if self.final_at_shortest is not None:
            out["final_at_shortest"] = _table_json(self.final_at_shortest)
        out["sensitivity"] = [r.to_json() for r in self.sensitivity]
        if self.groups is not None:
            out["groups"] = {g: _table_json(t) for g, t in self.groups.groups.items()}
            out["worst_group"] = {"final": _table_json(self.groups.worst_final),
                                  "rounds_to_target": _rtt_json(self.groups.worst_rtt),
                                  "pareto": [p.to_json() for p in self.groups.pareto],
                                  "pareto_png": self.groups.pareto_png}
        return out


def _table_json(table: FinalTable) -> dict[str, object]:
    return {strat: row.to_json() for strat, row in table.items()}


@dataclass(frozen=True)
class Report:
    """What `write_report` wrote: the tables of each definition (``report.json`` is their
    ``to_json``), the pictures' file names and ``report.md``."""

    definitions: dict[str, DefinitionReport]
    gaussians_png: str | None
    confusion_png: dict[str, str] | None
    markdown: Path

    def to_json(self, with_markdown: bool = True) -> dict[str, object]:
        out: dict[str, object] = {
            "definitions": {d: r.to_json() for d, r in self.definitions.items()}}
        if self.gaussians_png is not None:
            out["gaussians_png"] = self.gaussians_png
        if self.confusion_png is not None:
            out["confusion_png"] = self.confusion_png
        if with_markdown:
            out["markdown"] = str(self.markdown)
        return out
