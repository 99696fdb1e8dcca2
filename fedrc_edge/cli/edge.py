"""An edge: `ingest` (one round from a base) and `edge run` (a federation's rounds)."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Annotated

import typer

from ..files import storage
from ..files.storage import PathOrURL
from .common import (
    LOC,
    LOCS,
    AllowSplitsOpt,
    ClipFactorOpt,
    CompressOpt,
    ConfigOpt,
    DeviceOpt,
    ExecutorOpt,
    FedArg,
    ForceOpt,
    ImageTopicOpt,
    IntervalOpt,
    JsonOpt,
    KrumFOpt,
    KrumMOpt,
    LabelSpaceOpt,
    MaskTopicOpt,
    MaxChunkOpt,
    MaxPixelsOpt,
    MetricsFileOpt,
    OnceOpt,
    RayAddressOpt,
    RobustOpt,
    SignKeyOpt,
    TensorboardOpt,
    TrimBetaOpt,
    TrustedKeysOpt,
    codec_option,
    decode_limits,
    emit,
    emit_written,
    known_name,
    load_key,
    parse_size,
    robust_rule,
    roster_from,
    topics,
    utc_now,
)


def ingest(
    logdirs: Annotated[list[PathOrURL], typer.Argument(**LOCS, help="This edge's log folders "
                                                       "(one subfolder a vehicle).")],
    base: Annotated[PathOrURL, typer.Option("--base", **LOC,
                                            help="Global checkpoint to start from.")],
    edge_id: Annotated[str, typer.Option("--edge-id", help="This edge's id (e.g. the city).")],
    out: Annotated[PathOrURL, typer.Option("--out", **LOC, help="Edge checkpoint to write.")],
    local_epochs: Annotated[
        int | None, typer.Option(help="tau_1 as epochs over each vehicle's frames.")
    ] = None,
    local_steps: Annotated[int | None, typer.Option(help="tau_1 as optimizer steps.")] = None,
    edge_rounds: Annotated[int, typer.Option(help="tau_2: edge aggregations this round.")] = 1,
    input_size: Annotated[
        str | None, typer.Option(help="Training input size HxW (default: the model's, from "
                                      "init); images bilinear, masks nearest.")
    ] = None,
    state_dir: Annotated[
        PathOrURL | None, typer.Option(**LOC,
                                       help="Per-vehicle and edge strategy state between rounds.")
    ] = None,
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    batch_size: Annotated[int, typer.Option(help="Batch size.")] = 8,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 3e-4,
    weight_decay: Annotated[float, typer.Option(help="Weight decay.")] = 1e-4,
    optimizer: Annotated[str, typer.Option(help="adam (the paper's) or sgd.")] = "adam",
    flip: Annotated[bool, typer.Option("--flip", help="Random horizontal flips.")] = False,
    crop: Annotated[bool, typer.Option("--crop", help="Random scale crops.")] = False,
    cache_frames: Annotated[
        int, typer.Option(help="Decoded frames kept per vehicle (beyond: stream each epoch).")
    ] = 512,
    strategy: Annotated[
        str | None, typer.Option(help="Must match the base's strategy if given.")
    ] = None,
    weighting: Annotated[
        str | None, typer.Option(help="Must match the base's weighting if given.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of shuffling, augmentation, dropout.")] = 0,
    device: DeviceOpt = "auto",
    stats_cache: Annotated[
        PathOrURL | None, typer.Option(**LOC,
                                       help="Statistics cache (default ~/.cache/fedrc-edge).")
    ] = None,
    trusted_keys: TrustedKeysOpt = None,
    sign_key: SignKeyOpt = None,
    allow_splits: AllowSplitsOpt = False,
    allow_label_loss: Annotated[
        bool, typer.Option("--allow-label-loss", help="Train even when under 10% of a "
                                                       "vehicle's mask pixels map to a class "
                                                       "(a wrong --label-space does that).")
    ] = False,
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    compress: CompressOpt = None,
    robust: RobustOpt = None,
    clip_factor: ClipFactorOpt = None,
    trim_beta: TrimBetaOpt = None,
    krum_f: KrumFOpt = None,
    krum_m: KrumMOpt = None,
    force: ForceOpt = False,
    config: ConfigOpt = None,
    tensorboard: TensorboardOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Edge round: every vehicle trains from the edge model, the edge aggregates them with
    the strategy's weights (FedRC by default), tau_2 times, and writes the edge checkpoint.
    The strategy comes from the base checkpoint (chosen at `fedrc init`)."""
    from ..edge.edge_round import IngestOptions
    from ..edge.edge_round import ingest as do_ingest
    from ..edge.executors import make_executor
    from ..edge.training import TrainConfig
    from ..maths.labels import SPACES
    from ..runtime.progress import progress
    from ..vehicle_logs.fleet import ReadOptions, default_cache_dir

    known_name("label space", label_space, SPACES)
    size = parse_size(input_size) if input_size else None  # None: the base's
    cfg = TrainConfig(size, batch_size, lr, (0.9, 0.999), weight_decay,
                      local_epochs, local_steps, flip, crop, cache_frames, optimizer)
    opts = IngestOptions(edge_id, cfg, edge_rounds, seed, device, state_dir,
                         ReadOptions(topics(image_topic, mask_topic), label_space,
                                     stats_cache or default_cache_dir(),
                                     limits=decode_limits(max_pixels, max_chunk_bytes)), force,
                         load_key(sign_key), roster_from(trusted_keys),
                         allow_splits=allow_splits,
                         allow_label_loss=allow_label_loss, tensorboard=tensorboard,
                         strategy=strategy, weighting=weighting,
                         robust=robust_rule(robust, clip_factor, trim_beta, krum_f, krum_m),
                         compress=codec_option(compress))
    ex = make_executor(executor, ray_address)
    try:
        with progress(f"fedrc ingest {edge_id}", not as_json) as sink:
            res = do_ingest(logdirs, base, out, replace(opts, executor=ex), progress=sink)
    finally:
        ex.close()
    h = res.header
    lines = [f"wrote {res.path} (edge {edge_id}, round {h.round}, strategy "
             f"{h.strategy.name}, weighting {h.strategy.weighting})",
             f"{'vehicle':<16} {'n':>6} {'distance':>10} {'weight':>8} {'proportion':>10} "
             f"{'steps':>6} {'loss':>8}"]
    for c in h.children:
        lines.append(f"{c.id:<16} {c.n:>6} {c.distance:>10.3e} {c.weight:>8.4f} "
                     f"{c.proportion:>10.4f} {c.steps:>6} {c.final_loss or 0.0:>8.4f}")
    emit_written(res, "edge", lines, as_json)


edge_app = typer.Typer(no_args_is_help=True, help="An edge of a federation that runs itself "
                       "through a shared folder or bucket (formats/federation.md).")


@edge_app.command("run")
def edge_run(
    fed: FedArg,
    logdirs: Annotated[list[PathOrURL], typer.Argument(**LOCS, help="This edge's log "
                                                       "folders (one subfolder a vehicle).")],
    edge_id: Annotated[str, typer.Option("--edge-id", help="This edge's id (e.g. the city).")],
    local_epochs: Annotated[int | None, typer.Option(help="tau_1 as epochs.")] = None,
    local_steps: Annotated[int | None, typer.Option(help="tau_1 as optimizer steps.")] = None,
    edge_rounds: Annotated[int, typer.Option(help="tau_2: edge aggregations a round.")] = 1,
    batch_size: Annotated[int, typer.Option(help="Batch size.")] = 8,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 3e-4,
    state_dir: Annotated[PathOrURL | None, typer.Option(**LOC, help="Strategy state between "
                                                        "rounds.")] = None,
    label_space: LabelSpaceOpt = None,
    seed: Annotated[int, typer.Option(help="Seed of shuffling, augmentation, dropout.")] = 0,
    device: DeviceOpt = "auto",
    stats_cache: Annotated[PathOrURL | None, typer.Option(**LOC, help="Statistics cache.")
                           ] = None,
    trusted_keys: TrustedKeysOpt = None,
    sign_key: SignKeyOpt = None,
    allow_splits: AllowSplitsOpt = False,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    once: OnceOpt = False,
    interval: IntervalOpt = 60.0,
    metrics_file: MetricsFileOpt = None,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Contribute to each round of the federation at FED: find the newest global, verify
    it, run the same ingest as `fedrc ingest` from it, and publish the edge checkpoint into
    the round (create-only: a second instance of this edge is told and exits 0). Stops when
    the federation ends, or at SIGTERM."""

    from ..edge.edge_round import IngestOptions
    from ..edge.executors import make_executor
    from ..edge.runner import EdgeAction, edge_step
    from ..edge.training import TrainConfig
    from ..formats.federation import Layout, read_manifest
    from ..maths.labels import SPACES
    from ..maths.option_values import number
    from ..runtime.polling import poll
    from ..runtime.progress import progress
    from ..vehicle_logs.fleet import ReadOptions, default_cache_dir

    known_name("label space", label_space, SPACES)
    number("--interval", interval, 0.0)
    cfg = TrainConfig(None, batch_size, lr, local_epochs=local_epochs,
                      local_steps=local_steps)
    opts = IngestOptions(edge_id, cfg, edge_rounds, seed, device, state_dir,
                         ReadOptions(label_space=label_space,
                                     cache_dir=stats_cache or default_cache_dir()),
                         sign_key=load_key(sign_key), roster=roster_from(trusted_keys),
                         allow_splits=allow_splits)
    layout = Layout(storage.location(fed))
    manifest = read_manifest(layout)
    manifest.verify(str(layout.manifest), opts.roster)
    log = logging.getLogger("fedrc")

    def say(action: EdgeAction) -> None:
        log.info(f"{utc_now()} edge {edge_id} {action.action}: {action.message}")

    ex = make_executor(executor, ray_address)
    try:
        with progress(f"fedrc edge run {edge_id}", not as_json) as sink:
            from ..federation.metrics_file import edge_gauges
            from ..federation.runner_loop import RunnerLoop

            loop: RunnerLoop[EdgeAction] = RunnerLoop(
                {"federation": str(fed), "edge": edge_id}, metrics_file,
                lambda line: log.info(f"{utc_now()} edge {edge_id}: {line}"),
                lambda a, t0, t1: edge_gauges(fed, edge_id, a, t0, t1))

            def step() -> EdgeAction:
                return loop.run(lambda: edge_step(
                    fed, logdirs, replace(opts, executor=ex), sink, manifest,
                    lambda line: log.info(f"{utc_now()} edge {edge_id}: {line}")))

            last = poll(step, lambda a: a.action == "federation-ended", once, interval, say)
    finally:
        ex.close()
    if as_json:
        emit(last.to_json(), True, "")
