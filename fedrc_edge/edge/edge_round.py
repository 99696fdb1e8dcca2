"""`fedrc ingest`: an edge's round. Vehicles train from the edge model; the edge aggregates
them with the strategy's weights, tau_2 times; the edge checkpoint records it all."""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from ..codecs import Codec
from ..errors import FedrcError, UsageError
from ..files import storage
from ..files.guards import check_folder_writable, check_not_splits, check_output, check_readable
from ..files.storage import Location, location
from ..formats.checkpoint import Written, open_checkpoint, stage_checkpoint
from ..formats.compressed import codec_of, encode_update
from ..formats.header import BaseRef, ChildRecord, CodecRecord, FileRecord, GaussianRecord, Header
from ..formats.provenance import file_input, provenance
from ..formats.signing import CLOUD_ID, Roster, SigningKey, require_valid
from ..maths.labels import check_compatible, label_space
from ..maths.option_values import check_ident, integer, number
from ..maths.update_floor import DEFAULT_MIN_UPDATE_SCALE
from ..maths.weights import ChildWeights
from ..models import build_model
from ..models.device import pick_device
from ..models.from_checkpoint import check_input_size, check_model_values
from ..runtime.progress import ProgressSink
from ..runtime.tracking import EventLog, require_tensorboard, run_folder
from ..strategies import ClientContext, Strategy, is_parameter, state_name, strategy_from_json
from ..strategies.base import KeyedTensors
from ..strategies.node import NodeAggregation
from ..strategies.robust import RobustPlan, RobustRule, SetMeasures, group_of
from ..vehicle_logs.fleet import (
    FleetStats,
    KeepFrames,
    ReadOptions,
    VehicleStats,
    file_record,
    fleet_logs,
    fleet_stats,
)
from .executors import Executor, LocalExecutor, VehicleJob
from .frames import FrameCache, VehicleFrames
from .state_dir import StateDir
from .training import TrainConfig, TrainResult, planned_steps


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
    # what the user expects of the base (its strategy and weighting are chosen at init):
    # a base that says otherwise is refused (exit 2)
    strategy: str | None = None
    weighting: str | None = None
    robust: RobustRule | None = None  # a robust rule over the vehicles in place of the mean
    # the clip bound's floor: this fraction of the start's norm
    min_update_scale: float = DEFAULT_MIN_UPDATE_SCALE
    # how the contribution's parameters are stored (None: the codec the base records, or
    # none); a lossy codec keeps what it dropped in the state folder (error feedback)
    compress: Codec | None = None

    def __post_init__(self) -> None:
        integer("--seed", self.seed)
        number("--min-update-scale", self.min_update_scale, 0.0, 1.0)
        integer("--edge-rounds", self.edge_rounds, 1)
        number("min_label_fraction", self.min_label_fraction, 0.0, 1.0)
        number("warn_label_fraction", self.warn_label_fraction, 0.0, 1.0)
        if self.tensorboard is not None:
            require_tensorboard()
        check_ident("--edge-id", self.edge_id)

    def check_base(self, header: Header) -> None:
        """The base's strategy and weighting are the ones asked for (when asked)."""
        chosen = header.strategy
        if self.strategy is not None and self.strategy != chosen.name:
            raise UsageError(f"--strategy {self.strategy} contradicts the base's strategy "
                             f"{chosen.name} (chosen at init)")
        if self.weighting is not None and self.weighting != chosen.weighting:
            raise UsageError(f"--weighting {self.weighting} contradicts the base's weighting "
                             f"{chosen.weighting} (chosen at init)")
        if self.compress is not None and header.codec is not None \
                and self.compress.record() != header.codec.to_json():
            raise UsageError(f"--compress {self.compress.text()} contradicts the federation's "
                             f"codec {header.codec.text()} (the base records it)")

    def codec(self, header: Header) -> Codec:
        """The codec of this contribution: the one asked for, else the base's."""
        if self.compress is not None:
            return self.compress
        return codec_of(header.codec, "the base")


def _seed(*parts: object) -> int:
    digest = hashlib.sha256(repr(parts).encode()).digest()
    return int.from_bytes(digest[:4], "little")


@dataclass(frozen=True)
class Base:
    """The global checkpoint an edge's round starts from, opened, checked, verified and
    read once: the round, its state folder and the command share it."""

    where: str  # as the user named it
    header: Header
    sha256: str
    size: int  # bytes
    tensors: dict[str, torch.Tensor]


def open_base(path: str | Path, roster: Roster | None = None) -> Base:
    """Open a global checkpoint to train from: a global (not an edge) checkpoint of a known
    model whose tensors fit it, its signature valid (with ``roster``: the cloud's key's),
    its values finite."""
    with open_checkpoint(path) as ck:
        header = ck.header
        if header.kind != "global":
            raise FedrcError(f"{path}: is an {header.kind} checkpoint; ingest starts "
                             "from a global checkpoint")
        from ..models.from_checkpoint import check_model_fit

        check_model_fit(ck)
        sha, check = ck.hash_and_verify()
        require_valid(str(path), check)
        if roster is not None:  # a base is the cloud's: signed by the key for `cloud`
            roster.check(str(path), CLOUD_ID, check)
        tensors = {t.name: ck.read(t.name) for t in ck.file.tensors}
        check_model_values(str(path), {n: tensors[n] for n in ck.model_names})
        return Base(str(path), header, sha, ck.file.size, tensors)


def ingest(
    logdirs: Sequence[str | Path],
    base: str | Path | Base,
    out: str | Path,
    opts: IngestOptions,
    progress: ProgressSink | None = None,
) -> Written:
    """An edge's round: train every vehicle, aggregate, and commit the edge checkpoint and
    the state folder together (a killed ingest leaves the previous round intact). ``base``
    is the global checkpoint's location, or the one ``open_base`` opened."""
    base_path = base.where if isinstance(base, Base) else base
    check_readable([base_path, *logdirs], "input")
    check_output(out, [base_path, *logdirs], opts.force)
    if not opts.allow_splits:
        check_not_splits(logdirs)
    if opts.state_dir is not None:
        check_folder_writable(opts.state_dir, "--state-dir")
    opened = base if isinstance(base, Base) else open_base(base, opts.roster)
    opts.check_base(opened.header)
    if opts.state_dir is None:
        return _ingest(logdirs, opened, location(out), opts, None, progress)
    head = opened.header
    with StateDir(opts.state_dir, head.model.name, head.strategy.name) as sd:
        return _ingest(logdirs, opened, location(out), opts, sd, progress)


def _ingest(logdirs: Sequence[str | Path], base: Base, out: Location, opts: IngestOptions,
            sd: StateDir | None, progress: ProgressSink | None) -> Written:
    strategy, train = _round_plan(base, opts)
    device = pick_device(opts.device)
    fleet = _read_fleet(logdirs, base.header, train, opts, progress)
    model = build_model(base.header.model.name, base.header.model.num_classes)
    start = _edge_start(strategy, base, model)
    if sd is not None:
        sd.resolve(base.sha256, base.header, base.size)
    edge_state = _nested(sd.load("edge", opts.edge_id, start.shapes)) \
        if sd and strategy.node_state("edge") else {}
    veh_state = {v.id: _nested(sd.load("vehicle", v.id, start.shapes))
                 for v in fleet.vehicles} if sd and strategy.vehicle_state else {}
    edge = _Edge(strategy, model, train, device, start.shapes, start.down,
                 [sum(col) for col in zip(*(v.class_pixels() for v in fleet.vehicles),
                                          strict=True)],
                 _global_label_pixels(base.header, base.where),
                 (opts.seed, base.header.round, opts.edge_id), progress, opts.executor,
                 (base.header.model.name, base.header.model.num_classes),
                 robust=opts.robust, min_update_scale=opts.min_update_scale)
    frames = {v.id: _vehicle_frames(v, train, opts) for v in fleet.vehicles}
    if progress is not None:
        progress.phase("training", opts.edge_rounds * sum(
            planned_steps(v.gaussian.n, train) for v in fleet.vehicles), "steps")
    done = _run_edge_rounds(edge, fleet, frames, start.model, edge_state, veh_state, opts,
                            base.header.round + 1)
    tensors = dict(done.model)
    for key in strategy.upward():
        for k in start.shapes:
            tensors[state_name(key, k)] = done.up[key][k]
    header = _edge_header(base, fleet, edge, done, train, opts, logdirs, str(device))
    states = {("vehicle", vid): _flat(st) for vid, st in done.vehicle_state.items()}
    if done.edge_state:
        states[("edge", opts.edge_id)] = _flat(done.edge_state)
    c = opts.codec(base.header)
    if c.name != "none":
        tensors, header = _compressed(c, tensors, header, base, sd, opts.edge_id, states)
    return _commit(out, header, tensors, opts, sd, base.sha256, states)


def _round_plan(base: Base, opts: IngestOptions) -> tuple[Strategy, TrainConfig]:
    """The base's strategy and the training configuration at the model's input size
    (unless one is given), refused before any log is read if the strategy needs a state
    folder and none is given."""
    strategy = strategy_from_json(base.header.strategy.to_json(), f"{base.where}: strategy")
    train = opts.train if opts.train.input_size else replace(
        opts.train, input_size=base.header.model.input_size)
    assert train.input_size is not None
    check_input_size(f"{base.where}: model.input_size", train.input_size)
    if strategy.keeps_state() and opts.state_dir is None:
        raise UsageError(f"strategy {strategy.name} keeps state between rounds: "
                         "give --state-dir DIR")
    return strategy, train


def _read_fleet(logdirs: Sequence[str | Path], header: Header, train: TrainConfig,
                opts: IngestOptions, progress: ProgressSink | None) -> FleetStats:
    """Every vehicle's statistics from one read of its logs (listed once), the decoded
    frames kept for training, and every vehicle checked before any trains: its id fits a
    header, its masks' label space fits the model, enough of them map to its classes."""
    logs = fleet_logs(logdirs)
    if progress is not None:
        progress.phase("statistics", len(logs), "logs")
    assert train.input_size is not None
    fleet = fleet_stats(logdirs, opts.read, progress=None if progress is None else (
        lambda f: progress.advance(1, storage.name(f.path))),
        keep=KeepFrames(train.input_size, train.cache_frames), executor=opts.executor,
        logs=logs)
    for v in fleet.vehicles:  # before any training: the header must be able to hold them
        check_ident(f"vehicle id (of {', '.join(f.path for f in v.files)[:200]})", v.id,
                    FedrcError)
    _check_labels(fleet.vehicles, header)
    _check_label_loss(fleet.vehicles, opts)
    return fleet


@dataclass(frozen=True)
class _Start:
    """What the edge's vehicles start from: the model (the strategy's start of its
    parameters), the parameters' shapes, and the cloud's state the global carries."""

    model: dict[str, torch.Tensor]
    shapes: dict[str, tuple[int, ...]]
    down: KeyedTensors


def _edge_start(strategy: Strategy, base: Base, model: torch.nn.Module) -> _Start:
    keys = list(model.state_dict().keys())
    missing = [k for k in keys if k not in base.tensors]
    if missing:
        raise FedrcError(f"{base.where}: lacks model tensor {missing[0]!r}")
    shapes = {k: tuple(base.tensors[k].shape) for k in keys
              if is_parameter(k, base.tensors[k].is_floating_point())}
    down = {key: {k: base.tensors.get(state_name(key, k), torch.zeros(shapes[k]))
                  for k in shapes} for key in strategy.node_state("cloud")}
    start = {k: base.tensors[k] for k in keys}
    start.update(strategy.start_model({k: start[k] for k in shapes}, down))
    return _Start(start, shapes, down)


def _vehicle_frames(v: VehicleStats, train: TrainConfig, opts: IngestOptions
                    ) -> VehicleFrames:
    """A vehicle's training frames: those the statistics pass kept, the rest decoded again
    each epoch."""
    assert train.input_size is not None
    return VehicleFrames([location(f.path) for f in v.files], label_space(v.label_space or ""),
                         train.input_size, opts.read.topics, train.cache_frames,
                         opts.read.limits, opts.frame_cache,
                         {f.path: f.kept for f in v.files if f.kept is not None},
                         opts.read.threads())


def _run_edge_rounds(edge: _Edge, fleet: FleetStats, frames: dict[str, VehicleFrames],
                     start: dict[str, torch.Tensor], edge_state: KeyedTensors,
                     veh_state: dict[str, KeyedTensors], opts: IngestOptions,
                     new_round: int) -> _Rounds:
    """The tau_2 edge rounds, with their TensorBoard run when asked for."""
    if opts.tensorboard is not None:
        edge.events = EventLog(run_folder(opts.tensorboard, f"edge-{opts.edge_id}",
                                          f"round-{new_round:03d}"))
    try:
        return _edge_rounds(edge, fleet.vehicles, (fleet.weights, new_round), frames, start,
                            edge_state, veh_state, opts.edge_rounds)
    finally:
        if edge.events is not None:
            edge.events.close()


def _edge_header(base: Base, fleet: FleetStats, edge: _Edge, done: _Rounds,
                 train: TrainConfig, opts: IngestOptions, logdirs: Sequence[str | Path],
                 device: str) -> Header:
    """The edge checkpoint's header: its vehicles with their Gaussians and weights, the
    pooled label histogram, the base it trained from, and its provenance."""
    cw, strategy = done.weighed, edge.strategy
    chosen = strategy.chosen_weights(cw, base.header.round + 1)
    weights = strategy.bound(chosen)
    losses: list[float | None] = list(cw.losses) if cw.losses else [None] * len(weights)
    children = tuple(
        replace(_vehicle_record(v, d, w, pr, f, done.records[v.id]),
                uncapped_weight=u if strategy.max_weight is not None else None, start_loss=s)
        for v, d, w, pr, f, u, s in zip(fleet.vehicles, cw.distances, weights, cw.proportion,
                                        cw.fedrc, chosen, losses, strict=True))
    config = {"edge_id": opts.edge_id, "edge_rounds": opts.edge_rounds,
              "training": train.to_json(), "strategy": strategy.to_json(),
              "image_topic": opts.read.topics.image, "mask_topic": opts.read.topics.mask,
              "label_space": opts.read.label_space,
              "logdirs": [str(d) for d in logdirs],
              "strategy_notes": strategy.round_notes(edge.global_hist is not None)}
    if edge.robust is not None:
        config["robust"] = {**edge.robust.to_json(), "edge_rounds": edge.robust_records}
    inputs = [file_input("base", base.where, base.sha256)]
    inputs += [file_input("log", f.path, f.sha256) for f in fleet.files]
    return Header(
        kind="edge", id=opts.edge_id, round=base.header.round + 1, model=base.header.model,
        strategy=base.header.strategy,
        stats=GaussianRecord(cw.parent.n, cw.parent.mean, cw.parent.var),
        children=children, label_pixels=tuple(edge.edge_hist),
        base=BaseRef(base.sha256, base.header.round), steps=done.effective_steps,
        start_loss=None if cw.losses is None else math.fsum(
            p * s for p, s in zip(cw.proportion, cw.losses, strict=True)),
        provenance=provenance(config, inputs, seed=opts.seed, device=device))


def _vehicle_record(v: VehicleStats, distance: float, weight: float, proportion: float,
                    fedrc: float, trained: _Trained) -> ChildRecord:
    """One vehicle as its edge's header lists it: Gaussian, weights, training and files."""
    g = v.gaussian
    return ChildRecord(
        v.id, "vehicle", g.n, g.mean, g.var, distance, weight, proportion,
        fedrc_weight=fedrc, frames=g.n, skipped=v.skipped, unlabeled=v.unlabeled,
        steps=trained.steps, final_loss=trained.loss, label_space=v.label_space,
        files=tuple(FileRecord(r["path"], r["sha256"], r["bytes"], r["frames"], r["skipped"],
                               r["damage"]) for r in map(file_record, v.files)))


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
    robust: RobustRule | None = None
    min_update_scale: float = DEFAULT_MIN_UPDATE_SCALE
    robust_records: list[dict[str, object]] = field(default_factory=list)  # per edge round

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

    def job(self, v: VehicleStats, frames: VehicleFrames, start: dict[str, torch.Tensor],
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
                          torch.get_num_threads(), r2 == 0 and self.strategy.needs_start_loss)


@dataclass
class _Trained:
    """A vehicle's training this round: optimizer steps over all edge rounds, last loss."""

    steps: int = 0
    loss: float | None = None


@dataclass
class _Rounds:
    """An edge's tau_2 aggregations: its model, state, what goes up, per-vehicle records."""

    model: dict[str, torch.Tensor]
    edge_state: KeyedTensors
    vehicle_state: dict[str, KeyedTensors]
    up: KeyedTensors
    records: dict[str, _Trained]
    effective_steps: float
    weighed: ChildWeights  # what the vehicles were weighed by (start losses included)


def _edge_rounds(edge: _Edge, vehicles: Sequence[VehicleStats], weighing: tuple[ChildWeights, int],
                 frames: dict[str, VehicleFrames], start: dict[str, torch.Tensor],
                 edge_state: KeyedTensors, veh_state: dict[str, KeyedTensors], rounds: int
                 ) -> _Rounds:
    """Train every vehicle and aggregate, ``rounds`` times, each round starting from the
    model the last one hands its children; ``weighing``: the vehicles' distances and sizes
    and the round the edge produces (a weighting on start losses has them after the first
    edge round's training, every vehicle's, before any is aggregated)."""
    records = {v.id: _Trained() for v in vehicles}
    carried: KeyedTensors = {}
    out, effective = start, 0.0
    cw, rnd = weighing
    weights = edge.strategy.weights(cw, rnd) if not edge.strategy.needs_start_loss else []
    for r2 in range(rounds):
        jobs = [edge.job(v, frames[v.id], start, veh_state.get(v.id, {}), r2) for v in vehicles]
        results: Iterable[TrainResult] = edge.executor.train(jobs, edge.model,
                                                             edge.step_reporter(r2))
        if r2 == 0 and edge.strategy.needs_start_loss:
            results = list(results)
            cw = replace(cw, losses=[_start_loss(res, v.id) for v, res in zip(vehicles, results,
                                                                             strict=True)])
            weights = edge.strategy.weights(cw, rnd)
        nodes = {k: NodeAggregation(edge.strategy, "edge", k, t.is_floating_point(),
                                    {key: ts[k] for key, ts in edge.down.items() if k in ts})
                 for k, t in start.items()}
        robust, values = None, {}
        if edge.robust is not None:  # every vehicle's model at once (else one at a time)
            results = list(results)
            robust = _vehicles_robust_plan(edge, vehicles, weights, results, start)
            values = _robust_values(robust, start, results)
        wts = list(weights) if robust is None else robust.weights
        for i, (v, p, res) in enumerate(zip(vehicles, wts, results, strict=True)):
            for k, node in nodes.items():
                node.add(values[k][i] if k in values else res.state[k], p, res.steps,
                         {key: t[k] for key, t in res.client.up.items()} if node.param else None)
            effective += p * res.steps
            edge.track(v.id, res, records[v.id].steps, r2)
            records[v.id].steps += res.steps
            records[v.id].loss = res.loss
            if res.client.state:
                veh_state[v.id] = res.client.state
        centers = _robust_centers(robust, values, wts, start)
        out, start, edge_state, carried = _finish_edge_round(nodes, start, edge_state, carried,
                                                             centers)
    return _Rounds(out, edge_state, veh_state, carried, records, effective, cw)


def _start_loss(res: TrainResult, vehicle: str) -> float:
    if res.start_loss is None:  # the job asked for it: a bug if it is missing
        raise AssertionError(f"vehicle {vehicle}: no start loss measured")
    return res.start_loss


def _vehicles_robust_plan(edge: _Edge, vehicles: Sequence[VehicleStats],
                          weights: Sequence[float], results: Sequence[TrainResult],
                          start: dict[str, torch.Tensor]) -> RobustPlan:
    """The edge's robust rule over its vehicles this edge round, from their updates (every
    vehicle's whole model is in memory here: no pieces)."""
    assert edge.robust is not None
    for warning in edge.robust.check_children(len(vehicles)):
        logging.getLogger("fedrc").warning(f"warning: {warning}")
    measures = SetMeasures(len(vehicles), edge.robust.needs_distances)
    for k, t in start.items():
        measures.add(group_of(k, t.is_floating_point()),
                     [res.state[k].reshape(-1) for res in results], t.reshape(-1))
    measures.set_floors(edge.min_update_scale)
    plan = edge.robust.plan(measures, weights, [v.id for v in vehicles])
    edge.robust_records.append(plan.record)
    return plan


def _robust_values(robust: RobustPlan, start: dict[str, torch.Tensor],
                   results: Sequence[TrainResult]) -> dict[str, list[torch.Tensor]]:
    """Each floating tensor's vehicle values as the rule sees them (clip: scaled back)."""
    out = {}
    for k, t in start.items():
        group = group_of(k, t.is_floating_point())
        if group is not None:
            out[k] = [robust.value(group, i, res.state[k], t).to(t.dtype)
                      for i, res in enumerate(results)]
    return out


def _robust_centers(robust: RobustPlan | None, values: dict[str, list[torch.Tensor]],
                    weights: Sequence[float], start: dict[str, torch.Tensor]
                    ) -> dict[str, torch.Tensor]:
    """A coordinate-wise rule's value of each floating tensor (none for the others)."""
    if robust is None or robust.rule is None or not robust.rule.coordinatewise:
        return {}
    import torch

    w = torch.tensor(list(weights), dtype=torch.float64)
    return {k: robust.rule.center([v.reshape(-1).double() for v in vs], w
                                  ).reshape(start[k].shape) for k, vs in values.items()}


def _check_labels(vehicles: Sequence[VehicleStats], header: Header) -> None:
    """Every vehicle's masks are in a label space the model can learn, and some pixel is."""
    for v in vehicles:
        if v.label_space is None:
            raise FedrcError(f"vehicle {v.id!r}: label space unknown (no fedrc metadata "
                             "record in its logs); pass --label-space")
        check_compatible(label_space(v.label_space), header.model.label_space,
                         f"the masks of vehicle {v.id!r}", header.provenance.label_space())
    for v in vehicles:
        if not any(v.class_pixels()):
            outside = sum(int(f.report["outside_labels"]) for f in v.files)
            raise FedrcError(f"vehicle {v.id!r}: no mask pixel is inside label space "
                             f"{v.label_space!r} ({outside} outside it); check --label-space "
                             "or the logs' mask topic")


def _check_label_loss(vehicles: Sequence[VehicleStats], opts: IngestOptions) -> None:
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


def _global_label_pixels(header: Header, where: str) -> list[int] | None:
    """The pooled label histogram a global checkpoint carries (none at round 0)."""
    hist = header.label_pixels
    if hist is None:
        return None
    if len(hist) != header.model.num_classes:
        raise FedrcError(f"{where}: label_pixels has {len(hist)} classes, the model "
                         f"{header.model.num_classes}")
    return [int(x) for x in hist]


def _finish_edge_round(
    nodes: dict[str, NodeAggregation], start: dict[str, torch.Tensor], state: KeyedTensors,
    carried: KeyedTensors, centers: dict[str, torch.Tensor],
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], KeyedTensors, KeyedTensors]:
    """One edge aggregation: the model written, the model the next edge round starts from,
    the edge's new state and what goes up to the cloud, all in the model's dtypes
    (``centers``: a coordinate-wise robust rule's values, in place of the means)."""
    out: dict[str, torch.Tensor] = {}
    nxt: dict[str, torch.Tensor] = {}
    new_state: KeyedTensors = {}
    up: KeyedTensors = {}
    for k, node in nodes.items():
        mine = {key: t[k] for key, t in state.items()} if node.param else {}
        fin = node.finish(start[k], mine, {key: t[k] for key, t in carried.items()}
                          if node.param else {}, centers.get(k))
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


CARRY = "carry"  # the state folder's kind for a codec's error feedback


def _compressed(c: Codec, tensors: dict[str, torch.Tensor], header: Header, base: Base,
                sd: StateDir | None, edge_id: str,
                states: dict[tuple[str, str], dict[str, torch.Tensor]]
                ) -> tuple[dict[str, torch.Tensor], Header]:
    """The contribution's tensors as the codec stores them (formats/codecs.md), the delta
    from the base plus what the last round's encoding dropped; what this one drops is
    committed with the checkpoint, in the state folder."""
    if sd is None and not c.lossless:
        raise UsageError(f"--compress {c.name} keeps what it drops for the next round "
                         "(error feedback): it needs --state-dir")
    shapes = {k: tuple(t.shape) for k, t in tensors.items()}
    carry = {k.split(".", 1)[1]: t for k, t in sd.load(CARRY, edge_id, shapes).items()} \
        if sd is not None else {}
    stored, left = encode_update(c, tensors, base.tensors, carry)
    if left:
        states[(CARRY, edge_id)] = {f"{CARRY}.{k}": t for k, t in left.items()}
    return stored, replace(header, codec=CodecRecord.from_json(c.record()))


def _flat(nested: KeyedTensors) -> dict[str, torch.Tensor]:
    return {f"{key}.{k}": t for key, ts in nested.items() for k, t in ts.items()}


def _commit(out: Location, header: Header, tensors: dict[str, torch.Tensor],
            opts: IngestOptions, sd: StateDir | None, base_sha: str,
            states: dict[tuple[str, str], dict[str, torch.Tensor]]) -> Written:
    """Checkpoint to its temp file, state folder and pointer, then the checkpoint in place:
    the round is done exactly when the checkpoint is (see state_dir)."""
    staged = stage_checkpoint(out, header, tensors, force=opts.force, sign_key=opts.sign_key)
    try:
        if sd is not None:
            sd.commit(header.round, base_sha, out, staged.sha256, staged.size, states)
        staged.publish()
    except BaseException:
        staged.abort()
        raise
    if sd is not None:
        sd.tidy()
    return Written(str(out), staged.sha256, staged.header)
