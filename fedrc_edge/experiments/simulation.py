"""`fedrc simulate EXPERIMENT.toml`: strategies x seeds x rounds through the same library
code and files as `init`, `ingest`, `merge` and `evaluate`. Resumable: a round whose global
checkpoint and metrics rows exist is not redone.

Layout under ``out``: ``RUN/global-rNNN.fedrc``, ``RUN/rNNN/EDGE.fedrc``, ``RUN/state/EDGE``,
``metrics.csv`` (one row per run, round and definition; with ``keep = "globals"``, the
default, a round's edge checkpoints are deleted once the next round is done),
``stats.json`` (the FedRC view of the data: vehicles, edges, cloud), and the report.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..applications.evaluation import evaluate
from ..cloud.cloud_round import MergeOptions, merge
from ..cloud.first_global import init_global
from ..edge.edge_round import IngestOptions, ingest
from ..edge.executors import Executor, make_executor
from ..edge.frames import FrameCache
from ..edge.training import TrainConfig
from ..errors import FedrcError, UsageError
from ..files.atomic import write_bytes
from ..files.config_files import packaged_schema, read_toml, validate
from ..formats.header import Header
from ..maths.weights import child_weights
from ..runtime.tracking import EventLog, log_merge, require_tensorboard, run_folder
from ..strategies import Strategy, make_strategy
from ..strategies.robust import RobustRule, robust_from_json
from ..vehicle_logs.fleet import ReadOptions, fleet_stats
from .attacks import Attack

METRICS = ("mIoU", "mPrecision", "mRecall", "mF1")
LITERAL = ("mPrecision_literal", "mF1_literal")  # never-predicted classes left out
COLUMNS = ("run", "strategy", "seed", "round", "definition", *METRICS, *LITERAL, "covers",
           "seconds", "group")  # group: a test subfolder (a city, a sequence); "" the whole set


@dataclass(frozen=True)
class RunSpec:
    label: str  # e.g. "fedprox(0.005)"
    strategy: dict[str, Any]
    seed: int
    rounds: int  # this entry's ``rounds``, else the file's

    @property
    def dirname(self) -> str:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.label)
        return f"{safe}-seed{self.seed}"


@dataclass(frozen=True)
class Experiment:
    path: Path
    raw: dict[str, Any]
    logs: Path
    test: Path
    out: Path
    edges: list[Path]

    @property
    def rounds(self) -> int:
        return int(self.raw.get("rounds", 10))

    def runs(self) -> list[RunSpec]:
        """One run per strategy entry and seed; an entry's seeds and rounds may override the
        file's (a longer horizon for the algorithms the comparison turns on)."""
        out = []
        for s in self.raw["strategy"]:
            label = s.get("label") or strategy_of(s).label()
            for seed in s.get("seeds", self.raw.get("seeds", [0])):
                out.append(RunSpec(str(label), dict(s), int(seed),
                                   int(s.get("rounds", self.rounds))))
        return out

    def train_config(self) -> TrainConfig:
        r = self.raw
        size = r.get("input_size", [64, 96])
        return TrainConfig((int(size[0]), int(size[1])),
                           batch_size=int(r.get("batch_size", 8)), lr=float(r.get("lr", 3e-4)),
                           weight_decay=float(r.get("weight_decay", 1e-4)),
                           local_epochs=r.get("local_epochs"), local_steps=r.get("local_steps"),
                           flip=bool(r.get("flip", False)), crop=bool(r.get("crop", False)),
                           optimizer=str(r.get("optimizer", "adam")))


# the keys of a [[strategy]] entry that are not the algorithm's parameters
ENTRY_KEYS = ("name", "weighting", "label", "tiers", "seeds", "rounds", "robust", "attack",
              "max_update_ratio")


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


def run_rules(entry: dict[str, Any], raw: dict[str, Any]) -> RunRules:
    """The entry's ``robust``, ``attack`` and ``max_update_ratio`` (else the file's)."""
    spec = dict(entry.get("robust") or raw.get("robust") or {})
    try:
        robust = robust_from_json(spec) if spec else None
    except UsageError as exc:
        raise FedrcError(f"[[strategy]] {entry['name']!r}: robust: {exc}") from exc
    attack = entry.get("attack")
    return RunRules(robust, str(spec.get("tiers", "cloud")),
                    float(entry.get("max_update_ratio", raw.get("max_update_ratio", 10.0))),
                    Attack.from_json(attack) if attack else None)


def strategy_of(entry: dict[str, Any]) -> Strategy:
    """The strategy of an experiment's ``[[strategy]]`` entry (its own keys aside)."""
    params = {k: v for k, v in entry.items()
              if k not in ENTRY_KEYS}
    try:
        return make_strategy(entry["name"], entry.get("weighting"), params, entry.get("tiers"))
    except UsageError as exc:  # a bad value in a file is bad input, not wrong use
        raise FedrcError(f"[[strategy]] {entry['name']!r}: {exc}") from exc


BUNDLED = "bundled:"  # `bundled:example_logs`: the logs shipped inside the package


def _path(base: Path, value: str) -> Path:
    """A path of an experiment file: relative to the file, or inside the installed package
    (``bundled:example_logs``), so that the example works wherever the file is copied."""
    if value.startswith(BUNDLED):
        from .demo import example_logs

        return (example_logs().parent / value[len(BUNDLED):]).resolve()
    return (base / value).resolve()


def experiment_schema() -> dict[str, Any]:
    """experiment.schema.json with every registered algorithm's parameters allowed in a
    ``[[strategy]]`` entry (so a typo is still an unknown key, and a new algorithm needs no
    edit here)."""
    from ..strategies import ALGORITHMS

    schema = packaged_schema("experiment")
    props = schema["properties"]["strategy"]["items"]["properties"]
    for cls in ALGORITHMS.values():
        for param in cls.params:
            props[param.name] = {"enum": list(param.choices)} if param.choices else {
                "type": "number"}
    return schema


def load_experiment(path: str | Path) -> Experiment:
    p = Path(path)
    raw = read_toml(p, "experiment")
    validate(raw, experiment_schema(), str(p))
    base = p.parent
    logs = _path(base, raw["logs"])
    test = _path(base, raw["test"]) if "test" in raw else logs / "test"
    out = (base / raw["out"]).resolve()
    if not logs.is_dir():
        raise FedrcError(f"{logs}: no such folder (run `fedrc import` first?)")
    edges = sorted(d for d in logs.iterdir() if d.is_dir() and d.resolve() != test)
    if not edges:
        raise FedrcError(f"{logs}: no edge folders")
    return Experiment(p, raw, logs, test, out, edges)


def _read_metrics(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@contextlib.contextmanager
def _table_lock(out: Path) -> Iterator[None]:
    """Shards of one experiment (`--shard`) share metrics.csv and confusion.json: each
    update re-reads and rewrites them under this lock."""
    with open(out / ".tables.lock", "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _record_round(out: Path, run: str, label: str, rnd: int, rows: list[dict[str, Any]],
                  ev: dict[str, Any]) -> None:
    """A round's metrics rows, and the newest round's confusion matrix of the run."""
    with _table_lock(out):
        table = [x for x in _read_metrics(out / "metrics.csv")
                 if not (x["run"] == run and int(x["round"]) == rnd)]
        _write_metrics(out / "metrics.csv", table + rows)
        path = out / "confusion.json"
        doc = json.loads(path.read_text()) if path.is_file() else {}
        doc[run] = {"strategy": label, "round": rnd, "classes": ev["classes"],
                    "matrix": ev["confusion"]}
        write_bytes(path, json.dumps(doc).encode(), force=True)


def _write_metrics(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in COLUMNS})
    write_bytes(path, buf.getvalue().encode(), force=True)


def data_view(exp: Experiment) -> dict[str, Any]:
    """Vehicles, edges and cloud as Gaussians with proportion and FedRC weights (Fig. 6)."""
    edges = []
    for d in exp.edges:
        fs = fleet_stats([d], ReadOptions(cache_dir=exp.out / "stats-cache"))
        edges.append({"id": d.name, **fs.to_json()})
    from ..maths.stats import Gaussian

    gs = [Gaussian.from_json(e["edge"]) for e in edges]
    cw = child_weights(gs)
    return {"edges": edges, "cloud": {**cw.parent.to_json(), "edges": [
        {"id": e["id"], **g.to_json(), "distance": d, "weight": w, "proportion": p}
        for e, g, d, w, p in zip(edges, gs, cw.distances, cw.fedrc, cw.proportion,
                                 strict=True)]}}


def simulate(path: str | Path, say: Callable[[str], None] = print,
             device: str | None = None, shard: tuple[int, int] = (1, 1),
             tensorboard: Path | None = None) -> dict[str, Any]:
    """Run the experiment (or, with ``shard = (k, n)``, its k-th of every n runs, so that n
    processes can share the machine and the output folder); resumes where it stopped. With
    ``tensorboard``, every round's metrics and edge weights go to one TensorBoard run per
    run of the experiment."""
    k, n = shard
    if not 1 <= k <= n:
        raise UsageError(f"--shard {k}/{n}: want K/N with 1 <= K <= N")
    if tensorboard is not None:
        require_tensorboard()
    exp = load_experiment(path)
    exp.out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(exp.path, exp.out / "experiment.toml")
    r = exp.raw
    dev = device or str(r.get("device", "auto"))
    stats_file = exp.out / "stats.json"
    if not stats_file.is_file():
        write_bytes(stats_file, json.dumps(data_view(exp), indent=1).encode(), force=True)
    cfg = exp.train_config()
    frames = FrameCache()
    ex = make_executor(str(r.get("executor", "local")), r.get("ray_address"))
    try:
        return _run(exp, shard, dev, cfg, frames, ex, say, tensorboard)
    finally:
        ex.close()


def _ingest_edge(job: tuple[Path, Path, Path, IngestOptions]) -> str:
    """One edge's round of a simulation (a Ray task with ``executor = "ray"``)."""
    edir, base, out, opts = job
    return ingest([edir], base, out, opts).path


def _first_global(rdir: Path, run: RunSpec, r: dict[str, Any]) -> Path:
    """The run's round-0 global (written on its first start)."""
    g = rdir / "global-r000.fedrc"
    if not g.is_file():
        size = r.get("input_size", [64, 96])
        init_global(g, str(r.get("model", "deeplabv3plus-tiny")),
                    str(r.get("label_space", "camvid11")), strategy_of(run.strategy),
                    (int(size[0]), int(size[1])), seed=run.seed,
                    backbone_weights=r.get("backbone_weights"))
    return g


def _honest_twin(exp: Experiment, run: RunSpec) -> RunSpec | None:
    """The run this one is, round for round, until its attack starts: the same entry but
    for its attack and its label, the same seed."""
    def same(entry: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in entry.items() if k not in ("attack", "label", "seeds")}

    for other in exp.runs():
        if other.seed == run.seed and "attack" not in other.strategy \
                and same(other.strategy) == same(run.strategy):
            return other
    return None


def _share_honest_rounds(exp: Experiment, run: RunSpec, rules: RunRules,
                         done: set[tuple[str, int]], say: Callable[[str], None]
                         ) -> set[tuple[str, int]]:
    """An attacked run's rounds before its attack are its honest twin's (the same seeds,
    code and files): copied when the twin has them, for a strategy that keeps no state
    between rounds (its state folders could not be copied as of that round). Returns the
    rounds copied."""
    if rules.attack is None or rules.attack.from_round <= 1:
        return set()
    twin = _honest_twin(exp, run)
    strategy = strategy_of(run.strategy)
    if twin is None or strategy.vehicle_state or strategy.node_state("edge") \
            or strategy.node_state("cloud"):
        return set()
    rounds = range(1, rules.attack.from_round)
    src, dst = exp.out / twin.dirname, exp.out / run.dirname
    if all((run.dirname, j) in done for j in rounds):
        return set()
    with _table_lock(exp.out):  # the twin may have run in this process or another shard
        table = _read_metrics(exp.out / "metrics.csv")
        have = {(x["run"], int(x["round"])) for x in table}
        if not all((twin.dirname, j) in have and (src / f"global-r{j:03d}.fedrc").is_file()
                   for j in rounds):
            return set()
        for j in (0, *rounds):
            shutil.copyfile(src / f"global-r{j:03d}.fedrc", dst / f"global-r{j:03d}.fedrc")
        table = [x for x in table
                 if not (x["run"] == run.dirname and int(x["round"]) in rounds)]
        copied = [{**x, "run": run.dirname, "strategy": run.label} for x in table
                  if x["run"] == twin.dirname and int(x["round"]) in rounds]
        _write_metrics(exp.out / "metrics.csv", table + copied)
    say(f"{run.label} seed {run.seed}: rounds 1-{rounds[-1]} are {twin.label}'s (no attack "
        "before its round " f"{rules.attack.from_round}), copied")
    return {(run.dirname, j) for j in rounds}


def _attack(rules: RunRules, written: list[Path], base: Path, rnd: int) -> None:
    """The lying edges' checkpoints of this round, rewritten (just after they were
    trained: a resumed round whose edge files exist was attacked already)."""
    if rules.attack is None:
        return
    for e in written:
        if rules.attack.applies(e.stem, rnd):
            rules.attack.apply(e, base)


def _metric_rows(run: Any, rnd: int, secs: float, ev: dict[str, Any]) -> list[dict[str, Any]]:
    """A round's rows of metrics.csv, one per definition for the whole test set (group "")
    and for each of its subfolders (``evaluate --by-folder``'s groups)."""
    scored = [("", ev), *sorted((ev.get("groups") or {}).items())]
    return [{"run": run.dirname, "strategy": run.label, "seed": run.seed, "round": rnd,
             "definition": definition, "seconds": f"{secs:.2f}", "group": group,
             **{m: doc[definition][m] for m in (*METRICS, *LITERAL)},
             "covers": "/".join(str(doc[definition]["covers"][m])
                                for m in (*METRICS, *LITERAL))}
            for group, doc in scored for definition in ("paper", "dataset")]


def _track_round(root: Path, run: str, rnd: int, ev: dict[str, Any],
                 header: Header) -> None:
    """One round of one run in its TensorBoard run: every metric by both definitions, and
    the cloud's weight (and distance) of each edge."""
    with EventLog(run_folder(root, run)) as events:
        for definition in ("paper", "dataset"):
            for m in (*METRICS, *LITERAL):
                value = ev[definition][m]
                if value is not None:
                    events.scalar(f"{definition}/{m}", value, rnd)
        log_merge(events, header)


def _say_resume(say: Callable[[str], None], runs: list[RunSpec],
                done: set[tuple[str, int]]) -> None:
    """One line on a rerun: what the output folder already holds, so that a resumed or an
    already finished experiment reads as such in the log."""
    total = sum(run.rounds for run in runs)
    have = sum((run.dirname, rnd) in done for run in runs for rnd in range(1, run.rounds + 1))
    if have == total and total:
        say(f"everything done already: {total} rounds of {len(runs)} runs are in the output "
            "folder; rebuilding the report only")
    elif have:
        say(f"resuming: {have} of {total} rounds are done already, {total - have} to run")


def _run(exp: Experiment, shard: tuple[int, int], dev: str, cfg: TrainConfig,
         frames: FrameCache, ex: Executor, say: Callable[[str], None],
         tensorboard: Path | None = None) -> dict[str, Any]:
    """Every run of this shard, round by round, resuming where the files say."""
    k, n = shard
    r = exp.raw
    metrics_path = exp.out / "metrics.csv"
    done = {(x["run"], int(x["round"])) for x in _read_metrics(metrics_path)}
    t_start = time.perf_counter()
    mine = [run for i, run in enumerate(exp.runs()) if i % n == k - 1]
    _say_resume(say, mine, done)
    for run in mine:
        rules = run_rules(run.strategy, r)
        rdir = exp.out / run.dirname
        rdir.mkdir(exist_ok=True)
        done |= _share_honest_rounds(exp, run, rules, done, say)
        g = _first_global(rdir, run, r)
        for rnd in range(1, run.rounds + 1):
            nxt = rdir / f"global-r{rnd:03d}.fedrc"
            if nxt.is_file() and (run.dirname, rnd) in done:
                g = nxt
                continue
            t0 = time.perf_counter()
            edges, todo = [], []
            for edir in exp.edges:
                e = rdir / f"r{rnd:03d}" / f"{edir.name}.fedrc"
                e.parent.mkdir(exist_ok=True)
                opts = IngestOptions(edir.name, cfg, edge_rounds=int(r.get("edge_rounds", 1)),
                                     seed=run.seed * 1000 + rnd, device=dev,
                                     state_dir=rdir / "state" / edir.name,
                                     read=ReadOptions(cache_dir=exp.out / "stats-cache"),
                                     force=True,
                                     frame_cache=frames if ex.name == "local" else None,
                                     robust=rules.at("edge"))
                if not e.is_file():
                    todo.append((edir, g, e, opts))
                edges.append(e)
            for _ in ex.map(_ingest_edge, todo):  # the round's edges, in parallel on Ray
                pass
            _attack(rules, [job[2] for job in todo], g, rnd)
            merged = merge(edges, nxt, MergeOptions(base_path=g, force=True,
                                                    max_update_ratio=rules.max_update_ratio,
                                                    robust=rules.at("cloud")))
            ev = evaluate(nxt, [exp.test], device=dev, by_folder=True)
            if tensorboard is not None:
                _track_round(tensorboard, run.dirname, rnd, ev, merged.header)
            secs = time.perf_counter() - t0
            _record_round(exp.out, run.dirname, run.label, rnd, _metric_rows(run, rnd, secs, ev),
                          ev)
            say(f"{run.label} seed {run.seed} round {rnd}/{run.rounds}: mIoU "
                f"{ev['paper']['mIoU']:.2f} (paper) {ev['dataset']['mIoU']:.2f} (dataset), "
                f"{secs:.1f} s")
            if str(r.get("keep", "globals")) == "globals" and rnd > 1:
                shutil.rmtree(rdir / f"r{rnd - 1:03d}", ignore_errors=True)
            g = nxt
    from .report import write_report

    report = write_report(exp.out)
    return {"out": str(exp.out), "metrics": str(metrics_path), "report": report,
            "seconds": time.perf_counter() - t_start}
