"""`fedrc ingest`: an edge's round. Vehicles train from the edge model; the edge aggregates
them with the strategy's weights, tau_2 times; the edge checkpoint records it all."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from .checkpoint import (
    FORMAT,
    STATE_PREFIX,
    VERSION,
    check_model_fit,
    open_checkpoint,
    stage_checkpoint,
)
from .errors import FedrcError, UsageError
from .frames import VehicleFrames
from .guards import check_folder_writable, check_output, check_readable
from .labels import check_compatible, label_space
from .models import build_model
from .progress import ProgressSink
from .provenance import file_input, provenance
from .signing import Roster, SigningKey, require_valid
from .state_dir import StateDir
from .strategies import Aggregate, Strategy
from .training import ClientTerms, TrainConfig, fedir_weights, planned_steps, train_vehicle
from .vehicle_logs.fleet import ReadOptions, file_record, find_logs, fleet_stats


@dataclass(frozen=True)
class IngestOptions:
    """How an edge runs its round: its id, local training, tau_2, seed, device, state
    folder, how logs are read, and what it signs and trusts."""

    edge_id: str
    train: TrainConfig = field(default_factory=TrainConfig)
    edge_rounds: int = 1
    seed: int = 0
    device: str = "auto"
    state_dir: Path | None = None
    read: ReadOptions = field(default_factory=ReadOptions)
    force: bool = False
    sign_key: SigningKey | None = None
    roster: Roster | None = None  # when given, the base must be signed by the cloud's key


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise FedrcError("--device cuda asked for, but no CUDA device is available")
    try:
        return torch.device(name)
    except RuntimeError as exc:
        raise UsageError(f"unknown device {name!r}") from exc


def edge_state_keys(strategy: Strategy) -> tuple[str, ...]:
    """Server state an edge keeps itself; SCAFFOLD's c is the cloud's alone."""
    return () if strategy.name == "scaffold" else strategy.spec.node_state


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
    if opts.state_dir is not None:
        check_folder_writable(opts.state_dir, "--state-dir")
    if opts.state_dir is None:
        return _ingest(logdirs, base_path, Path(out), opts, None, progress)
    with open_checkpoint(base_path) as base:
        head = base.header
    with StateDir(opts.state_dir, head["model"]["name"], head["strategy"]["name"]) as sd:
        return _ingest(logdirs, base_path, Path(out), opts, sd, progress)


def _ingest(
    logdirs: Sequence[str | Path],
    base_path: str | Path,
    out: Path,
    opts: IngestOptions,
    sd: StateDir | None,
    progress: ProgressSink | None,
) -> dict[str, Any]:
    if out.exists() and not opts.force:
        raise FedrcError(f"{out} exists; pass --force to overwrite it")
    if opts.edge_rounds < 1:
        raise UsageError("--edge-rounds must be at least 1")
    if not opts.edge_id or any(ord(c) < 32 or ord(c) == 127 for c in opts.edge_id):
        raise UsageError(f"--edge-id {opts.edge_id!r} must be non-empty text without control "
                         "characters")
    with open_checkpoint(base_path) as base:
        header = base.header
        if header["kind"] != "global":
            raise FedrcError(f"{base_path}: is an {header['kind']} checkpoint; ingest starts "
                             "from a global checkpoint")
        check_model_fit(base)
        base_sha, check = base.hash_and_verify()
        require_valid(str(base_path), check)
        if opts.roster is not None:
            opts.roster.check(str(base_path), header["id"], check)
        base_tensors = {t.name: base.read(t.name) for t in base.file.tensors}
    strategy = Strategy.from_json(header["strategy"])
    model_info = header["model"]
    train = opts.train if opts.train.input_size else replace(
        opts.train, input_size=(int(model_info["input_size"][0]), int(model_info["input_size"][1])))
    assert train.input_size is not None
    spec = strategy.spec
    if (spec.vehicle_state or spec.node_state) and opts.state_dir is None:
        raise UsageError(f"strategy {strategy.name} keeps state between rounds: "
                         "give --state-dir DIR")
    device = pick_device(opts.device)

    if progress is not None:
        progress.phase("statistics", len(find_logs(logdirs)), "logs")
    fleet = fleet_stats(logdirs, opts.read, progress=None if progress is None else (
        lambda f: progress.advance(1, Path(f.path).name)))
    for v in fleet.vehicles:
        if v.label_space is None:
            raise FedrcError(f"vehicle {v.id!r}: label space unknown (no fedrc metadata "
                             "record in its logs); pass --label-space")
        check_compatible(label_space(v.label_space), model_info["label_space"],
                         f"the masks of vehicle {v.id!r}",
                         header["provenance"]["config"].get("label_space"))
    for v in fleet.vehicles:
        if not any(v.class_pixels()):
            outside = sum(int(f.report["outside_labels"]) for f in v.files)
            raise FedrcError(f"vehicle {v.id!r}: no mask pixel is inside label space "
                             f"{v.label_space!r} ({outside} outside it); check --label-space "
                             "or the logs' mask topic")
    cw = fleet.weights
    weights = cw.chosen(strategy.weighting)

    model = build_model(model_info["name"], model_info["num_classes"])
    model_keys = list(model.state_dict().keys())
    missing = [k for k in model_keys if k not in base_tensors]
    if missing:
        raise FedrcError(f"{base_path}: lacks model tensor {missing[0]!r}")
    edge_w = {k: base_tensors[k] for k in model_keys}
    param_names = [k for k, _ in model.named_parameters()]
    shapes = {k: tuple(edge_w[k].shape) for k in param_names}
    c_global = {k: base_tensors.get(f"{STATE_PREFIX}c.{k}", torch.zeros_like(edge_w[k]))
                for k in param_names} if strategy.name == "scaffold" else {}

    edge_keys = edge_state_keys(strategy)
    if sd is not None:
        sd.resolve(base_sha, header)
    edge_state = sd.load("edge", opts.edge_id, shapes) if sd and edge_keys else {}
    veh_state = {v.id: sd.load("vehicle", v.id, shapes) for v in fleet.vehicles} \
        if sd and spec.vehicle_state else {}

    parent_hist = [sum(col) for col in zip(*(v.class_pixels() for v in fleet.vehicles),
                                           strict=True)]
    frames = {v.id: VehicleFrames([Path(f.path) for f in v.files], label_space(v.label_space or ""),
                                  train.input_size, opts.read.topics,
                                  train.cache_frames, opts.read.limits)
              for v in fleet.vehicles}
    records: dict[str, dict[str, Any]] = {v.id: {"steps": 0, "loss": None} for v in fleet.vehicles}
    dc_sum = {k: torch.zeros_like(edge_w[k], dtype=torch.float64) for k in param_names} \
        if strategy.name == "scaffold" else {}
    effective_steps = 0.0
    if progress is not None:
        progress.phase("training", opts.edge_rounds * sum(
            planned_steps(v.gaussian.n, train) for v in fleet.vehicles), "steps")
    for r2 in range(opts.edge_rounds):
        aggs = {k: Aggregate(strategy) for k in model_keys}
        round_tau = 0.0
        for v, p in zip(fleet.vehicles, weights, strict=True):

            model.load_state_dict(edge_w)
            terms = ClientTerms(start=edge_w)
            vs = veh_state.get(v.id, {})
            if strategy.name == "feddyn":
                terms.g = {k: vs.get(f"g.{k}", torch.zeros_like(edge_w[k])) for k in param_names}
            if strategy.name == "scaffold":
                terms.c = c_global
                terms.c_k = {k: vs.get(f"c.{k}", torch.zeros_like(edge_w[k]))
                             for k in param_names}
            if strategy.name == "fedir":
                terms.class_weights = fedir_weights(parent_hist, v.class_pixels())
            step = None if progress is None else (
                lambda vid=v.id, r=r2: progress.advance(1, f"vehicle {vid}, edge round {r + 1}"))
            res = train_vehicle(model, frames[v.id], train, strategy, terms,
                                _seed(opts.seed, header["round"], opts.edge_id, r2, v.id), device,
                                step)
            for k in model_keys:
                aggs[k].add(res.state[k], p, res.steps, edge_w[k])
            round_tau += p * res.steps
            rec = records[v.id]
            rec["steps"] += res.steps
            rec["loss"] = res.loss
            if strategy.name == "feddyn":
                veh_state[v.id] = {f"g.{k}": t for k, t in res.new_g.items()}
            if strategy.name == "scaffold":
                old = terms.c_k
                for k in param_names:
                    dc_sum[k].add_((res.new_c_k[k] - old[k]).to(torch.float64))
                veh_state[v.id] = {f"c.{k}": t for k, t in res.new_c_k.items()}
        new_w: dict[str, torch.Tensor] = {}
        new_state: dict[str, torch.Tensor] = {}
        for k in model_keys:
            state = {key: edge_state[f"{key}.{k}"] for key in edge_keys
                     if f"{key}.{k}" in edge_state}
            t, st = aggs[k].finish(k, edge_w[k], state)
            new_w[k] = t
            for key, val in st.items():
                new_state[f"{key}.{k}"] = val
        edge_w = new_w
        if new_state:
            edge_state = new_state
        effective_steps += round_tau

    tensors = dict(edge_w)
    if strategy.name == "scaffold":
        for k in param_names:
            tensors[f"{STATE_PREFIX}dc.{k}"] = dc_sum[k].to(torch.float32)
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
              "logdirs": [str(d) for d in logdirs]}
    inputs = [file_input("base", base_path, base_sha)]
    inputs += [file_input("log", f.path, f.sha256) for f in fleet.files]
    out_header: dict[str, Any] = {
        "format": FORMAT, "version": VERSION, "kind": "edge", "id": opts.edge_id,
        "round": int(header["round"]) + 1, "model": model_info, "strategy": header["strategy"],
        "stats": cw.parent.to_json(), "children": children,
        "base": {"sha256": base_sha, "round": int(header["round"])},
        "steps": effective_steps,
        "provenance": provenance(config, inputs, seed=opts.seed, device=str(device)),
    }
    states = {("vehicle", vid): st for vid, st in veh_state.items()}
    if edge_state:
        states[("edge", opts.edge_id)] = edge_state
    sha = _commit(out, out_header, tensors, opts, sd, base_sha, states)
    return {"path": str(out), "sha256": sha, "header": out_header}


def _commit(out: Path, header: dict[str, Any], tensors: dict[str, torch.Tensor],
            opts: IngestOptions, sd: StateDir | None, base_sha: str,
            states: dict[tuple[str, str], dict[str, torch.Tensor]]) -> str:
    """Checkpoint to its temp file, state folder and pointer, then the checkpoint in place:
    the round is done exactly when the checkpoint is (see state_dir)."""
    staged = stage_checkpoint(out, header, tensors, force=opts.force, sign_key=opts.sign_key)
    try:
        if sd is not None:
            sd.commit(int(header["round"]), base_sha, out, staged.sha256, states)
        staged.publish()
    except BaseException:
        staged.abort()
        raise
    if sd is not None:
        sd.tidy()
    return staged.sha256
