"""`fedrc simulate EXPERIMENT.toml`: strategies x seeds x rounds through the same library
code and files as `init`, `ingest`, `merge` and `evaluate`. Resumable: a round whose global
checkpoint and metrics rows exist is not redone, and a run whose every round has its rows is
finished, whether or not its globals are still on disk (they stay on the machine that ran it).

Layout under ``out``: ``RUN/global-rNNN.fedrc``, ``RUN/rNNN/EDGE.fedrc``, ``RUN/state/EDGE``,
``metrics.csv`` (one row per run, round and definition; with ``keep = "globals"``, the
default, a round's edge checkpoints are deleted once the next round is done),
``stats.json`` (the FedRC view of the data: vehicles, edges, cloud), and the report.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ..applications.evaluation import evaluate
from ..cloud.cloud_round import MergeOptions, merge
from ..cloud.downlink import publish_global
from ..cloud.first_global import init_global
from ..codecs import Codec
from ..edge.edge_round import IngestOptions, ingest
from ..edge.executors import Executor, make_executor
from ..edge.frames import FrameCache
from ..edge.training import TrainConfig
from ..errors import FedrcError, UsageError
from ..files.atomic import write_bytes
from ..files.config_files import packaged_schema, read_toml, validate
from ..files.guards import SPLIT_NAMES
from ..files.storage import sha256 as file_sha256
from ..formats.global_delta import rebuild_global
from ..formats.header import Header
from ..maths.weights import child_weights
from ..runtime.tracking import EventLog, log_merge, require_tensorboard, run_folder
from ..vehicle_logs.fleet import ReadOptions, fleet_stats
from .records import (
    DEFINITIONS,
    SCORES,
    CloudChild,
    CloudView,
    Confusion,
    EdgeView,
    ExperimentFile,
    MetricsRow,
    RoundKey,
    Run,
    RunRules,
    Scores,
    StatsView,
)
from .report import Report, write_report
from .tables import read_confusions, read_metrics, table_lock, write_confusions, write_metrics


@dataclass(frozen=True)
class Experiment:
    """An experiment file read and checked, its paths resolved (relative to the file)."""

    path: Path
    file: ExperimentFile
    logs: Path
    test: Path
    out: Path
    edges: list[Path]

    def runs(self) -> list[Run]:
        return self.file.runs()

    def train_config(self) -> TrainConfig:
        f = self.file
        return TrainConfig(f.input_size, batch_size=f.batch_size, lr=float(f.lr),
                           weight_decay=float(f.weight_decay), local_epochs=f.local_epochs,
                           local_steps=f.local_steps, flip=f.flip, crop=f.crop,
                           optimizer=f.optimizer)


@dataclass(frozen=True)
class SimulationResult:
    """What `simulate` did: the experiment as run (its defaults filled in), where its
    table and report are, and how long it took."""

    experiment: ExperimentFile
    out: Path
    metrics: Path
    report: Report
    seconds: float

    def to_json(self) -> dict[str, object]:
        return {"out": str(self.out), "metrics": str(self.metrics),
                "report": self.report.to_json(), "seconds": self.seconds,
                "experiment": self.experiment.to_json()}


BUNDLED = "bundled:"  # `bundled:example_logs`: the logs shipped inside the package


def _path(base: Path, value: str) -> Path:
    """A path of an experiment file: relative to the file, or inside the installed package
    (``bundled:example_logs``), so that the example works wherever the file is copied."""
    if value.startswith(BUNDLED):
        from .demo import example_logs

        return (example_logs().parent / value[len(BUNDLED):]).resolve()
    return (base / value).resolve()


def experiment_schema() -> dict[str, Any]:
    """experiment.schema.json with every registered algorithm's and weighting's parameters
    allowed in a ``[[strategy]]`` entry (so a typo is still an unknown key, and a new
    algorithm or weighting needs no edit here)."""
    from ..strategies import ALGORITHMS
    from ..strategies.params import MAX_WEIGHT
    from ..strategies.weightings import WEIGHTINGS

    schema = packaged_schema("experiment")
    props = schema["properties"]["strategy"]["items"]["properties"]
    params = [p for cls in ALGORITHMS.values() for p in cls.params]
    params += [p for w in WEIGHTINGS.values() for p in w.params] + [MAX_WEIGHT]
    for param in params:
        props[param.name] = {"enum": list(param.choices)} if param.choices else {
            "type": "number"}
    return schema


def load_experiment(path: str | Path) -> Experiment:
    """The experiment file read (bounded), checked against its schema, its folders found,
    then parsed once into its record."""
    p = Path(path)
    doc = read_toml(p, "experiment")
    validate(doc, experiment_schema(), str(p))
    base = p.parent
    logs = _path(base, doc["logs"])
    test = _path(base, doc["test"]) if "test" in doc else logs / "test"
    out = (base / doc["out"]).resolve()
    if not logs.is_dir():
        raise FedrcError(f"{logs}: no such folder (run `fedrc import` first?)")
    edges = sorted(d for d in logs.iterdir()
                   if d.is_dir() and d.resolve() != test and d.name not in SPLIT_NAMES)
    if not edges:
        raise FedrcError(f"{logs}: no edge folders")
    return Experiment(p, ExperimentFile.from_json(doc), logs, test, out, edges)


def _record_round(out: Path, run: Run, rnd: int, rows: list[MetricsRow],
                  confusion: Confusion) -> None:
    """A round's metrics rows, and the newest round's confusion matrix of the run."""
    with table_lock(out):
        table = [x for x in read_metrics(out / "metrics.csv") if x.key != run.key(rnd)]
        write_metrics(out / "metrics.csv", table + rows)
        runs = read_confusions(out / "confusion.json")
        runs[run.dirname] = confusion
        write_confusions(out / "confusion.json", runs)


def data_view(exp: Experiment) -> StatsView:
    """Vehicles, edges and cloud as Gaussians with proportion and FedRC weights (Fig. 6):
    the document ``stats.json`` holds."""
    fleets = [(d.name, fleet_stats([d], ReadOptions(cache_dir=exp.out / "stats-cache"))
               .to_json()) for d in exp.edges]
    from ..maths.stats import Gaussian

    gs = [Gaussian.from_json(doc["edge"]) for _, doc in fleets]
    cw = child_weights(gs)
    parent = cw.parent
    return StatsView(
        edges=[EdgeView(id=name, edge=doc["edge"], vehicles=doc["vehicles"])
               for name, doc in fleets],
        cloud=CloudView(n=parent.n, mean=parent.mean, var=parent.var, edges=[
            CloudChild(id=name, n=g.n, mean=g.mean, var=g.var, distance=d, weight=w,
                       proportion=p)
            for (name, _), g, d, w, p in zip(fleets, gs, cw.distances, cw.fedrc,
                                              cw.proportion, strict=True)]))


def simulate(path: str | Path, say: Callable[[str], None] = print,
             device: str | None = None, shard: tuple[int, int] = (1, 1),
             tensorboard: Path | None = None) -> SimulationResult:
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
    stats_file = exp.out / "stats.json"
    if not stats_file.is_file():
        write_bytes(stats_file, json.dumps(data_view(exp), indent=1).encode(), force=True)
    ex = make_executor(exp.file.executor, exp.file.ray_address)
    try:
        return _run(exp, _Session(shard, device or exp.file.device, exp.train_config(),
                                  FrameCache(), ex, say, tensorboard))
    finally:
        ex.close()


@dataclass(frozen=True)
class _Session:
    """What every round of one `simulate` call shares."""

    shard: tuple[int, int]
    device: str
    train: TrainConfig
    frames: FrameCache
    executor: Executor
    say: Callable[[str], None]
    tensorboard: Path | None


def _ingest_edge(job: tuple[Path, Path, Path, IngestOptions]) -> str:
    """One edge's round of a simulation (a Ray task with ``executor = "ray"``)."""
    edir, base, out, opts = job
    return ingest([edir], base, out, opts).path


def _first_global(rdir: Path, run: Run, f: ExperimentFile) -> Path:
    """The run's round-0 global (written on its first start)."""
    g = rdir / "global-r000.fedrc"
    if not g.is_file():
        init_global(g, f.model, f.label_space, run.entry.strategy(), f.input_size,
                    seed=run.seed, backbone_weights=f.backbone_weights)
    return g


def _honest_twin(exp: Experiment, run: Run) -> Run | None:
    """The run this one is, round for round, until its attack starts: the same entry but
    for its attack and its label, the same seed."""
    for other in exp.runs():
        if other.seed == run.seed and other.entry.attack is None \
                and other.entry.without_attack() == run.entry.without_attack():
            return other
    return None


def _share_honest_rounds(exp: Experiment, run: Run, rules: RunRules, done: set[RoundKey],
                         say: Callable[[str], None]) -> set[RoundKey]:
    """An attacked run's rounds before its attack are its honest twin's (the same seeds,
    code and files): copied when the twin has them, for a strategy that keeps no state
    between rounds (its state folders could not be copied as of that round). Returns the
    rounds copied."""
    if rules.attack is None or rules.attack.from_round <= 1:
        return set()
    twin = _honest_twin(exp, run)
    strategy = run.entry.strategy()
    if twin is None or strategy.vehicle_state or strategy.node_state("edge") \
            or strategy.node_state("cloud"):
        return set()
    rounds = range(1, rules.attack.from_round)
    src, dst = exp.out / twin.dirname, exp.out / run.dirname
    if all(run.key(j) in done for j in rounds):
        return set()
    with table_lock(exp.out):  # the twin may have run in this process or another shard
        table = read_metrics(exp.out / "metrics.csv")
        have = {x.key for x in table}
        if not all(twin.key(j) in have and (src / f"global-r{j:03d}.fedrc").is_file()
                   for j in rounds):
            return set()
        for j in (0, *rounds):
            shutil.copyfile(src / f"global-r{j:03d}.fedrc", dst / f"global-r{j:03d}.fedrc")
        table = [x for x in table if not (x.run == run.dirname and x.round in rounds)]
        copied = [replace(x, run=run.dirname, strategy=run.label) for x in table
                  if x.run == twin.dirname and x.round in rounds]
        write_metrics(exp.out / "metrics.csv", table + copied)
    say(f"{run.label} seed {run.seed}: rounds 1-{rounds[-1]} are {twin.label}'s (no attack "
        "before its round " f"{rules.attack.from_round}), copied")
    return {run.key(j) for j in rounds}


def _attack(rules: RunRules, written: list[Path], base: Path, rnd: int) -> None:
    """The lying edges' checkpoints of this round, rewritten (just after they were
    trained: a resumed round whose edge files exist was attacked already)."""
    if rules.attack is None:
        return
    for e in written:
        if rules.attack.applies(e.stem, rnd):
            rules.attack.apply(e, base)


def _metric_rows(run: Run, rnd: int, secs: float, ev: Mapping[str, Any]) -> list[MetricsRow]:
    """A round's rows of metrics.csv, one per definition for the whole test set (group "")
    and for each of its subfolders (``evaluate --by-folder``'s groups), from `evaluate`'s
    document."""
    scored = [("", ev), *sorted((ev.get("groups") or {}).items())]
    return [MetricsRow(run.dirname, run.label, run.seed, rnd, definition,
                       Scores.of(doc[definition]),
                       "/".join(str(doc[definition]["covers"][m]) for m in SCORES), secs, group)
            for group, doc in scored for definition in DEFINITIONS]


def _track_round(root: Path, run: str, rnd: int, ev: Mapping[str, Any],
                 header: Header) -> None:
    """One round of one run in its TensorBoard run: every metric by both definitions, and
    the cloud's weight (and distance) of each edge."""
    with EventLog(run_folder(root, run)) as events:
        for definition in DEFINITIONS:
            for m in SCORES:
                value = ev[definition][m]
                if value is not None:
                    events.scalar(f"{definition}/{m}", value, rnd)
        log_merge(events, header)


def _say_resume(say: Callable[[str], None], runs: list[Run], done: set[RoundKey]) -> None:
    """One line on a rerun: what the output folder already holds, so that a resumed or an
    already finished experiment reads as such in the log."""
    total = sum(run.rounds for run in runs)
    have = sum(run.key(rnd) in done for run in runs for rnd in range(1, run.rounds + 1))
    if have == total and total:
        say(f"everything done already: {total} rounds of {len(runs)} runs are in the output "
            "folder; rebuilding the report only")
    elif have:
        say(f"resuming: {have} of {total} rounds are done already, {total - have} to run")


def _run(exp: Experiment, s: _Session) -> SimulationResult:
    """Every run of this shard, round by round, resuming where the files say."""
    k, n = s.shard
    metrics_path = exp.out / "metrics.csv"
    done = {x.key for x in read_metrics(metrics_path)}
    t_start = time.perf_counter()
    mine = [run for i, run in enumerate(exp.runs()) if i % n == k - 1]
    _say_resume(s.say, mine, done)
    for run in mine:
        if all(run.key(rnd) in done for rnd in range(1, run.rounds + 1)):
            continue  # finished: its rows are the record, its globals may be gone
        rules = exp.file.rules(run.entry)
        rdir = exp.out / run.dirname
        rdir.mkdir(exist_ok=True)
        done |= _share_honest_rounds(exp, run, rules, done, s.say)
        g = _first_global(rdir, run, exp.file)
        for rnd in range(1, run.rounds + 1):
            nxt = rdir / f"global-r{rnd:03d}.fedrc"
            if not (nxt.is_file() and run.key(rnd) in done):
                _round(exp, s, run, rules, rnd, g, nxt)
            g = nxt
    return SimulationResult(exp.file, exp.out, metrics_path, write_report(exp.out),
                            time.perf_counter() - t_start)


def _round(exp: Experiment, s: _Session, run: Run, rules: RunRules, rnd: int, g: Path,
           nxt: Path) -> None:
    """One round of one run: its edges trained (those not on disk yet), attacked if the
    run says so, merged into ``nxt`` (through the run's codec both ways), scored on the
    test set and recorded with the bytes it moved."""
    t0 = time.perf_counter()
    rdir = exp.out / run.dirname
    c = exp.file.codec(run.entry)
    edges, todo = [], []
    for edir in exp.edges:
        e = rdir / f"r{rnd:03d}" / f"{edir.name}.fedrc"
        e.parent.mkdir(exist_ok=True)
        opts = IngestOptions(edir.name, s.train, edge_rounds=exp.file.edge_rounds,
                             seed=run.seed * 1000 + rnd, device=s.device,
                             state_dir=rdir / "state" / edir.name,
                             read=ReadOptions(cache_dir=exp.out / "stats-cache"), force=True,
                             frame_cache=s.frames if s.executor.name == "local" else None,
                             robust=rules.at("edge"), compress=c)
        if not e.is_file():
            todo.append((edir, g, e, opts))
        edges.append(e)
    for _ in s.executor.map(_ingest_edge, todo):  # the round's edges, in parallel on Ray
        pass
    _attack(rules, [job[2] for job in todo], g, rnd)
    merged_to = nxt if c.name == "none" else rdir / f"merged-r{rnd:03d}.fedrc"
    merged = merge(edges, merged_to, MergeOptions(base_path=g, force=True,
                                                  max_update_ratio=rules.max_update_ratio,
                                                  robust=rules.at("cloud")))
    if c.name != "none":
        _down(rdir, rnd, c, merged_to, g, nxt)
    moved = (sum(e.stat().st_size for e in edges), _downloaded(rdir, rnd, g) * len(edges))
    ev = evaluate(nxt, [exp.test], device=s.device, by_folder=True)
    if s.tensorboard is not None:
        _track_round(s.tensorboard, run.dirname, rnd, ev, merged.header)
    secs = time.perf_counter() - t0
    rows = [replace(x, bytes_up=moved[0], bytes_down=moved[1])
            for x in _metric_rows(run, rnd, secs, ev)]
    _record_round(exp.out, run, rnd, rows,
                  Confusion.from_json({"strategy": run.label, "round": rnd,
                                       "classes": ev["classes"], "matrix": ev["confusion"]}))
    s.say(f"{run.label} seed {run.seed} round {rnd}/{run.rounds}: mIoU "
          f"{ev['paper']['mIoU']:.2f} (paper) {ev['dataset']['mIoU']:.2f} (dataset), "
          f"{moved[0] / 2**20:.2f} MiB up, {moved[1] / 2**20:.2f} MiB down, {secs:.1f} s")
    if exp.file.keep == "globals" and rnd > 1:
        shutil.rmtree(rdir / f"r{rnd - 1:03d}", ignore_errors=True)


def _down(rdir: Path, rnd: int, c: Codec, merged: Path, g: Path, nxt: Path) -> None:
    """The round's global as the cloud publishes it under codec ``c`` (``nxt``, and its
    delta from ``g``), checked as an edge rebuilds it: the same sha256."""
    carry = rdir / "state" / "cloud"
    carry.mkdir(parents=True, exist_ok=True)
    dl = publish_global(merged, g, file_sha256(g), nxt, _delta(rdir, rnd), c,
                        carry / f"carry-r{rnd - 1:03d}.safetensors",
                        carry / f"carry-r{rnd:03d}.safetensors", force=True)
    check = rdir / f".rebuilt-r{rnd:03d}.fedrc"
    rebuild_global(dl.delta_path, g, check, force=True)  # refused unless sha256 matches
    check.unlink()
    merged.unlink()
    (carry / f"carry-r{rnd - 2:03d}.safetensors").unlink(missing_ok=True)


def _delta(rdir: Path, rnd: int) -> Path:
    return rdir / f"delta-r{rnd:03d}.fedrc"


def _downloaded(rdir: Path, rnd: int, g: Path) -> int:
    """What one edge downloaded to start round ``rnd``: the delta of the round before when
    the cloud published one (an edge that took part holds the global it is taken
    against), else the whole global."""
    delta = _delta(rdir, rnd - 1)
    return delta.stat().st_size if rnd > 1 and delta.is_file() else g.stat().st_size
