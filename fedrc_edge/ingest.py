"""`fedrc ingest`: an edge's round. Vehicles train from the edge model; the edge aggregates
them with the strategy's weights, tau_2 times; the edge checkpoint records it all."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from . import storage
from .checkpoint import (
    FORMAT,
    VERSION,
    check_model_fit,
    open_checkpoint,
    stage_checkpoint,
)
from .errors import FedrcError, UsageError
from .executors import Executor, LocalExecutor, VehicleJob
from .frames import FrameCache, VehicleFrames
from .guards import check_folder_writable, check_not_splits, check_output, check_readable
from .labels import check_compatible, label_space
from .models import build_model
from .models.device import pick_device
from .models.from_checkpoint import check_input_size, check_model_values
from .option_values import check_ident, integer, number
from .progress import ProgressSink
from .provenance import file_input, provenance
from .signing import CLOUD_ID, Roster, SigningKey, require_valid
from .state_dir import StateDir
from .storage import Location, location
from .strategies import (
    BufferAggregate,
    Child,
    ClientContext,
    Strategy,
    WeightedMean,
    state_name,
    strategy_from_json,
)
from .strategies.base import KeyedTensors
from .tracking import EventLog, require_tensorboard, run_folder
from .training import TrainConfig, TrainResult, planned_steps
from .vehicle_logs.fleet import KeepFrames, ReadOptions, file_record, find_logs, fleet_stats


@dataclass(frozen=True)
class IngestOptions:
    """How an edge runs its round: its id, local training, tau_2, seed, device, state
    folder, how logs are read, and what it signs and trusts."""

    edge_id: str
    train: TrainConfig = field(default_factory=TrainConfig)
    edge_rounds: int = 1
    seed: int = 0
    device: str = "auto"
    state_dir: Location | None = None
    read: ReadOptions = field(default_factory=ReadOptions)
    force: bool = False
    sign_key: SigningKey | None = None
    roster: Roster | None = None  # when given, the base must be signed by the cloud's key
    frame_cache: FrameCache | None = None  # decoded frames kept across calls (simulate)
    executor: Executor = field(default_factory=LocalExecutor)  # where vehicles train
    allow_splits: bool = False  # train on folders named test/, val/, ... (held-out splits)
    # Mask pixels that map to a class of the model: below warn_label_fraction a vehicle is
    # warned about, below min_label_fraction refused (a wrong --label-space turns most of a
    # mask into "ignore"), unless allow_label_loss.
    warn_label_fraction: float = 0.5
    min_label_fraction: float = 0.1
    allow_label_loss: bool = False
    tensorboard: Path | None = None  # a folder of TensorBoard runs (the tensorboard extra)

    def __post_init__(self) -> None:
        integer("--seed", self.seed)
        integer("--edge-rounds", self.edge_rounds, 1)
        number("min_label_fraction", self.min_label_fraction, 0.0, 1.0)
        number("warn_label_fraction", self.warn_label_fraction, 0.0, 1.0)
        if self.tensorboard is not None:
            require_tensorboard()
        check_ident("--edge-id", self.edge_id)


def _seed(*parts: object) -> int:
    digest = hashlib.sha256(repr(parts).encode()).digest()
    return int.from_bytes(digest[:4], "little")


def ingest(
    logdirs: Sequence[str | Path],
    base_path: str | Path,
    out: str | Path,
    opts: IngestOptions,
    progress: ProgressSink | None = None,
) -> dict[str, Any]:
    """An edge's round: train every vehicle, aggregate, and commit the edge checkpoint and
    the state folder together (a killed ingest leaves the previous round intact)."""
    check_readable([base_path, *logdirs], "input")
    check_output(out, [base_path, *logdirs], opts.force)
    if not opts.allow_splits:
        check_not_splits(logdirs)
    if opts.state_dir is not None:
        check_folder_writable(opts.state_dir, "--state-dir")
    if opts.state_dir is None:
        return _ingest(logdirs, base_path, location(out), opts, None, progress)
    with open_checkpoint(base_path) as base:
        head = base.header
    with StateDir(opts.state_dir, head["model"]["name"], head["strategy"]["name"]) as sd:
        return _ingest(logdirs, base_path, location(out), opts, sd, progress)


def _ingest(
    logdirs: Sequence[str | Path],
    base_path: str | Path,
    out: Location,
    opts: IngestOptions,
    sd: StateDir | None,
    progress: ProgressSink | None,
) -> dict[str, Any]:
    if storage.info(out) is not None and not opts.force:
        raise FedrcError(f"{out} exists; pass --force to overwrite it")
    with open_checkpoint(base_path) as base:
        header = base.header
        if header["kind"] != "global":
            raise FedrcError(f"{base_path}: is an {header['kind']} checkpoint; ingest starts "
                             "from a global checkpoint")
        check_model_fit(base)
        base_sha, check = base.hash_and_verify()
        base_size = base.file.size
        require_valid(str(base_path), check)
        if opts.roster is not None:  # a base is the cloud's: signed by the key for `cloud`
            opts.roster.check(str(base_path), CLOUD_ID, check)
        base_tensors = {t.name: base.read(t.name) for t in base.file.tensors}
        check_model_values(str(base_path), {n: base_tensors[n] for n in base.model_names})
    strategy = strategy_from_json(header["strategy"], f"{base_path}: strategy")
    model_info = header["model"]
    train = opts.train if opts.train.input_size else replace(
        opts.train, input_size=(int(model_info["input_size"][0]), int(model_info["input_size"][1])))
    assert train.input_size is not None
    check_input_size(f"{base_path}: model.input_size", train.input_size)
    if strategy.keeps_state() and opts.state_dir is None:
        raise UsageError(f"strategy {strategy.name} keeps state between rounds: "
                         "give --state-dir DIR")
    device = pick_device(opts.device)

    if progress is not None:
        progress.phase("statistics", len(find_logs(logdirs)), "logs")
    fleet = fleet_stats(logdirs, opts.read, progress=None if progress is None else (
        lambda f: progress.advance(1, storage.name(f.path))),
        keep=KeepFrames(train.input_size, train.cache_frames), executor=opts.executor)
    for v in fleet.vehicles:  # before any training: the header must be able to hold them
        check_ident(f"vehicle id (of {', '.join(f.path for f in v.files)[:200]})", v.id,
                    FedrcError)
    _check_labels(fleet.vehicles, model_info, header)
    _check_label_loss(fleet.vehicles, opts)
    cw = fleet.weights
    weights = cw.chosen(strategy.weighting)

    model = build_model(model_info["name"], model_info["num_classes"])
    model_keys = list(model.state_dict().keys())
    missing = [k for k in model_keys if k not in base_tensors]
    if missing:
        raise FedrcError(f"{base_path}: lacks model tensor {missing[0]!r}")
    param_names = [k for k, _ in model.named_parameters()]
    shapes = {k: tuple(base_tensors[k].shape) for k in param_names}
    down = {key: {k: base_tensors.get(state_name(key, k), torch.zeros(shapes[k]))
                  for k in param_names} for key in strategy.node_state("cloud")}
    edge_w = {k: base_tensors[k] for k in model_keys}
    edge_w.update(strategy.start_model({k: edge_w[k] for k in param_names}, down))

    if sd is not None:
        sd.resolve(base_sha, header, base_size)
    edge_state = _nested(sd.load("edge", opts.edge_id, shapes)) \
        if sd and strategy.node_state("edge") else {}
    veh_state = {v.id: _nested(sd.load("vehicle", v.id, shapes)) for v in fleet.vehicles} \
        if sd and strategy.vehicle_state else {}

    parent_hist = [sum(col) for col in zip(*(v.class_pixels() for v in fleet.vehicles),
                                           strict=True)]
    global_hist = _global_label_pixels(header, str(base_path))
    frames = {v.id: VehicleFrames([location(f.path) for f in v.files],
                                  label_space(v.label_space or ""),
                                  train.input_size, opts.read.topics,
                                  train.cache_frames, opts.read.limits, opts.frame_cache,
                                  {f.path: f.kept for f in v.files if f.kept is not None},
                                  opts.read.threads())
              for v in fleet.vehicles}
    if progress is not None:
        progress.phase("training", opts.edge_rounds * sum(
            planned_steps(v.gaussian.n, train) for v in fleet.vehicles), "steps")
    events = None if opts.tensorboard is None else EventLog(run_folder(
        opts.tensorboard, f"edge-{opts.edge_id}", f"round-{int(header['round']) + 1:03d}"))
    edge = _Edge(strategy, model, train, device, shapes, down, parent_hist, global_hist,
                 (opts.seed, header["round"], opts.edge_id), progress, opts.executor,
                 (model_info["name"], int(model_info["num_classes"])), events)
    try:
        done = _edge_rounds(edge, fleet.vehicles, weights, frames, edge_w, edge_state,
                            veh_state, opts.edge_rounds)
    finally:
        if events is not None:
            events.close()
    out_w, edge_state, veh_state, carried, records = (
        done.model, done.edge_state, done.vehicle_state, done.up, done.records)
    effective_steps = done.effective_steps

    tensors = dict(out_w)
    for key in strategy.upward():
        for k in param_names:
            tensors[state_name(key, k)] = carried[key][k]
    children: list[dict[str, Any]] = []
    for v, d, w, pr in zip(fleet.vehicles, cw.distances, weights, cw.proportion, strict=True):
        children.append({
            "id": v.id, "kind": "vehicle", **v.gaussian.to_json(), "distance": d, "weight": w,
            "proportion": pr, "fedrc_weight": cw.fedrc[len(children)],
            "frames": v.gaussian.n, "skipped": v.skipped, "unlabeled": v.unlabeled,
            "steps": records[v.id]["steps"], "final_loss": records[v.id]["loss"],
            "label_space": v.label_space,
            "files": [{k: fr[k] for k in ("path", "sha256", "bytes", "frames", "skipped",
                                          "damage")} for fr in map(file_record, v.files)],
        })
    config = {"edge_id": opts.edge_id, "edge_rounds": opts.edge_rounds,
              "training": train.to_json(), "strategy": strategy.to_json(),
              "image_topic": opts.read.topics.image, "mask_topic": opts.read.topics.mask,
              "label_space": opts.read.label_space,
              "logdirs": [str(d) for d in logdirs],
              "strategy_notes": strategy.round_notes(global_hist is not None)}
    inputs = [file_input("base", base_path, base_sha)]
    inputs += [file_input("log", f.path, f.sha256) for f in fleet.files]
    out_header: dict[str, Any] = {
        "format": FORMAT, "version": VERSION, "kind": "edge", "id": opts.edge_id,
        "round": int(header["round"]) + 1, "model": model_info, "strategy": header["strategy"],
        "stats": cw.parent.to_json(), "children": children, "label_pixels": parent_hist,
        "base": {"sha256": base_sha, "round": int(header["round"])},
        "steps": effective_steps,
        "provenance": provenance(config, inputs, seed=opts.seed, device=str(device)),
    }
    states = {("vehicle", vid): _flat(st) for vid, st in veh_state.items()}
    if edge_state:
        states[("edge", opts.edge_id)] = _flat(edge_state)
    sha = _commit(out, out_header, tensors, opts, sd, base_sha, states)
    return {"path": str(out), "sha256": sha, "header": out_header}


@dataclass
class _Edge:
    """What every vehicle of one edge's round shares."""

    strategy: Strategy
    model: torch.nn.Module
    train: TrainConfig
    device: torch.device
    shapes: dict[str, tuple[int, ...]]  # the parameters
    down: KeyedTensors  # the cloud's state, from the global checkpoint
    edge_hist: list[int]
    global_hist: list[int] | None
    seed: tuple[object, ...]  # (seed, round, edge id): each vehicle's seed derives from it
    progress: ProgressSink | None
    executor: Executor
    model_id: tuple[str, int]  # name, classes
    events: EventLog | None = None  # TensorBoard: each vehicle's loss, lr, samples/s

    def track(self, vid: str, res: TrainResult, first_step: int, r2: int) -> None:
        """A vehicle's round in the event log: its loss at every optimizer step (numbered
        across edge rounds), and per edge round its learning rate and samples a second."""
        if self.events is None:
            return
        for i, loss in enumerate(res.step_losses):
            self.events.scalar(f"loss/{vid}", loss, first_step + i + 1)
        self.events.scalar(f"lr/{vid}", self.train.lr, r2 + 1)
        if res.seconds > 0:
            self.events.scalar(f"samples_per_s/{vid}",
                               res.steps * self.train.batch_size / res.seconds, r2 + 1)

    def step_reporter(self, r2: int) -> Callable[[str], None] | None:
        """Progress: one step of vehicle ``vid`` in edge round ``r2``."""
        progress = self.progress
        if progress is None:
            return None
        return lambda vid: progress.advance(1, f"vehicle {vid}, edge round {r2 + 1}")

    def job(self, v: Any, frames: VehicleFrames, start: dict[str, torch.Tensor],
            state: KeyedTensors, r2: int) -> VehicleJob:
        """Vehicle ``v``'s local update in edge round ``r2``, from ``start``, as a job."""
        ctx = ClientContext(
            start={k: start[k] for k in self.shapes},
            state={key: {k: state.get(key, {}).get(k, torch.zeros(shape))
                         for k, shape in self.shapes.items()}
                   for key in self.strategy.vehicle_state},
            down=self.down, label_pixels=v.class_pixels(), edge_label_pixels=self.edge_hist,
            global_label_pixels=self.global_hist, lr=self.train.lr)
        return VehicleJob(v.id, self.model_id, start, ctx, self.strategy.to_json(), self.train,
                          frames, _seed(*self.seed, r2, v.id), str(self.device),
                          torch.get_num_threads())


@dataclass
class _Rounds:
    """An edge's tau_2 aggregations: its model, state, what goes up, per-vehicle records."""

    model: dict[str, torch.Tensor]
    edge_state: KeyedTensors
    vehicle_state: dict[str, KeyedTensors]
    up: KeyedTensors
    records: dict[str, dict[str, Any]]
    effective_steps: float


def _edge_rounds(edge: _Edge, vehicles: Sequence[Any], weights: Sequence[float],
                 frames: dict[str, VehicleFrames], start: dict[str, torch.Tensor],
                 edge_state: KeyedTensors, veh_state: dict[str, KeyedTensors], rounds: int
                 ) -> _Rounds:
    """Train every vehicle and aggregate, ``rounds`` times, each round starting from the
    model the last one hands its children."""
    records: dict[str, dict[str, Any]] = {v.id: {"steps": 0, "loss": None} for v in vehicles}
    carried: KeyedTensors = {}
    out, effective = start, 0.0
    for r2 in range(rounds):
        aggs: dict[str, WeightedMean] = {
            k: edge.strategy.aggregator("edge") if k in edge.shapes else BufferAggregate()
            for k in start}
        jobs = [edge.job(v, frames[v.id], start, veh_state.get(v.id, {}), r2) for v in vehicles]
        results = edge.executor.train(jobs, edge.model, edge.step_reporter(r2))
        for v, p, res in zip(vehicles, weights, results, strict=True):
            for k, agg in aggs.items():
                agg.add(res.state[k], Child(p, res.steps, {
                    key: t[k] for key, t in res.client.up.items()} if k in edge.shapes else {}))
            effective += p * res.steps
            edge.track(v.id, res, records[v.id]["steps"], r2)
            records[v.id]["steps"] += res.steps
            records[v.id]["loss"] = res.loss
            if res.client.state:
                veh_state[v.id] = res.client.state
        out, start, edge_state, carried = _finish_edge_round(aggs, start, edge_state, carried,
                                                             edge.shapes)
    return _Rounds(out, edge_state, veh_state, carried, records, effective)


def _check_labels(vehicles: Sequence[Any], model_info: dict[str, Any],
                  header: dict[str, Any]) -> None:
    """Every vehicle's masks are in a label space the model can learn, and some pixel is."""
    for v in vehicles:
        if v.label_space is None:
            raise FedrcError(f"vehicle {v.id!r}: label space unknown (no fedrc metadata "
                             "record in its logs); pass --label-space")
        check_compatible(label_space(v.label_space), model_info["label_space"],
                         f"the masks of vehicle {v.id!r}",
                         header["provenance"]["config"].get("label_space"))
    for v in vehicles:
        if not any(v.class_pixels()):
            outside = sum(int(f.report["outside_labels"]) for f in v.files)
            raise FedrcError(f"vehicle {v.id!r}: no mask pixel is inside label space "
                             f"{v.label_space!r} ({outside} outside it); check --label-space "
                             "or the logs' mask topic")


def _check_label_loss(vehicles: Sequence[Any], opts: IngestOptions) -> None:
    """How much of each vehicle's masks maps to a class of the model: a mask read in the
    wrong label space keeps a few pixels and trains on them, silently, unless said."""
    for v in vehicles:
        total = sum(int(x) for f in v.files for x in f.mask_values)
        kept = sum(v.class_pixels())
        share = kept / total if total else 0.0
        what = (f"vehicle {v.id!r}: {kept:,} of {total:,} mask pixels ({100 * share:.1f}%) "
                f"map to a class in label space {v.label_space!r}; the rest are ignored")
        if share < opts.min_label_fraction and not opts.allow_label_loss:
            raise FedrcError(f"{what}. Check --label-space (or the logs' metadata), or pass "
                             "--allow-label-loss to train on them anyway")
        if share < opts.warn_label_fraction:
            logging.getLogger("fedrc").warning(f"warning: {what}; check --label-space")


def _global_label_pixels(header: dict[str, Any], where: str) -> list[int] | None:
    """The pooled label histogram a global checkpoint carries (none at round 0)."""
    hist = header.get("label_pixels")
    if hist is None:
        return None
    if len(hist) != int(header["model"]["num_classes"]):
        raise FedrcError(f"{where}: label_pixels has {len(hist)} classes, the model "
                         f"{header['model']['num_classes']}")
    return [int(x) for x in hist]


def _finish_edge_round(
    aggs: dict[str, WeightedMean], start: dict[str, torch.Tensor], state: KeyedTensors,
    carried: KeyedTensors, params: dict[str, tuple[int, ...]],
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], KeyedTensors, KeyedTensors]:
    """One edge aggregation: the model written, the model the next edge round starts from,
    the edge's new state and what goes up to the cloud, all in the model's dtypes."""
    out: dict[str, torch.Tensor] = {}
    nxt: dict[str, torch.Tensor] = {}
    new_state: KeyedTensors = {}
    up: KeyedTensors = {}
    for k, agg in aggs.items():
        mine = {key: t[k] for key, t in state.items()} if k in params else {}
        fin = agg.finish(start[k], mine, {key: t[k] for key, t in carried.items()}
                         if k in params else {})
        dtype = start[k].dtype
        out[k] = fin.model.to(dtype)
        nxt[k] = out[k] if fin.next_start is None else fin.next_start.to(dtype)
        for key, t in fin.state.items():
            new_state.setdefault(key, {})[k] = t
        for key, t in fin.up.items():
            up.setdefault(key, {})[k] = t
    return out, nxt, new_state or state, up


def _nested(flat: dict[str, torch.Tensor]) -> KeyedTensors:
    """State-folder tensors ``KEY.PARAM`` as KEY -> PARAM -> tensor."""
    out: KeyedTensors = {}
    for name, t in flat.items():
        key, param = name.split(".", 1)
        out.setdefault(key, {})[param] = t
    return out


def _flat(nested: KeyedTensors) -> dict[str, torch.Tensor]:
    return {f"{key}.{k}": t for key, ts in nested.items() for k, t in ts.items()}


def _commit(out: Location, header: dict[str, Any], tensors: dict[str, torch.Tensor],
            opts: IngestOptions, sd: StateDir | None, base_sha: str,
            states: dict[tuple[str, str], dict[str, torch.Tensor]]) -> str:
    """Checkpoint to its temp file, state folder and pointer, then the checkpoint in place:
    the round is done exactly when the checkpoint is (see state_dir)."""
    staged = stage_checkpoint(out, header, tensors, force=opts.force, sign_key=opts.sign_key)
    try:
        if sd is not None:
            sd.commit(int(header["round"]), base_sha, out, staged.sha256, staged.size, states)
        staged.publish()
    except BaseException:
        staged.abort()
        raise
    if sd is not None:
        sd.tidy()
    return staged.sha256
