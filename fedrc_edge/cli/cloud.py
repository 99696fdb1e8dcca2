"""The cloud and its federation: `init` (round 0), `merge` (a round), `cloud start | run |
policy` (a federation that runs itself) and `status` (watching one)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Any

import typer

from ..errors import UsageError
from ..files import storage
from ..files.storage import PathOrURL
from ..maths.option_values import number
from ..maths.update_floor import DEFAULT_MIN_UPDATE_SCALE
from ..maths.weight_bound import DEFAULT_BOUND
from .common import (
    LOC,
    LOCAL,
    LOCS,
    ClipFactorOpt,
    CompressOpt,
    ConfigOpt,
    DeviceOpt,
    FedArg,
    ForceOpt,
    ImageTopicOpt,
    IntervalOpt,
    JsonOpt,
    KrumFOpt,
    KrumMOpt,
    LabelSpaceOpt,
    MaskTopicOpt,
    MetricsFileOpt,
    MinUpdateScaleOpt,
    OnceOpt,
    RobustOpt,
    SignKeyOpt,
    TensorboardOpt,
    TrimBetaOpt,
    TrustedKeysOpt,
    codec_option,
    emit,
    emit_written,
    given_params,
    key_values,
    known_name,
    load_key,
    parse_size,
    robust_json,
    robust_rule,
    roster_from,
    utc_now,
    warn,
)


def init(
    out: Annotated[PathOrURL, typer.Option("--out", **LOC,
                                           help="The global checkpoint to write (G0).")],
    model: Annotated[str, typer.Option(help="Model name; see `fedrc models`.")] = (
        "deeplabv3plus-resnet50"
    ),
    label_space: Annotated[
        str, typer.Option(help="Label space the model trains in (cityscapes-*, camvid11, carla).")
    ] = "cityscapes-labelid",
    strategy: Annotated[str, typer.Option(help="Algorithm; see `fedrc strategies`.")] = "fedrc",
    weighting: Annotated[
        str | None,
        typer.Option(help="proportion | fedrc | uniform | tempered | schedule | floor | qffl "
                          "(default: the strategy's own; see `fedrc strategies`; a "
                          "weighting's parameters go in --param, e.g. gamma=0.5)."),
    ] = None,
    mu: Annotated[float | None, typer.Option(help="FedProx mu (default 0.005).")] = None,
    alpha: Annotated[float | None, typer.Option(help="FedDyn alpha (default 0.01).")] = None,
    beta: Annotated[float | None, typer.Option(help="FedAvgM beta (default 0.9).")] = None,
    server_lr: Annotated[
        float | None, typer.Option(help="FedAvgM / FedAdam server learning rate (Flower's "
                                        "server_learning_rate; defaults 1.0 / 0.01).")
    ] = None,
    tiers: Annotated[
        str | None, typer.Option(help="Where the server rule acts: cloud | edge | both "
                                      "(FedAvgM, FedAdam: cloud; FedDyn: edge).")
    ] = None,
    param: Annotated[
        list[str] | None, typer.Option("--param", metavar="KEY=VALUE",
                                       help="Any other strategy parameter (repeatable); see "
                                            "`fedrc strategies`.")
    ] = None,
    max_weight: Annotated[
        float | None, typer.Option(help="An explicit cap on any one child's weight, both "
                                        "tiers (at least 1/K of K). Default: none, the paper's "
                                        "weights; at the cloud an edge's self-reported n is "
                                        "held to plausible limits (formats/strategies.md).")
    ] = DEFAULT_BOUND,
    input_size: Annotated[
        str | None, typer.Option(help="Training input size HxW (images resized bilinearly; "
                                      "masks nearest). Default: the label space's, camvid11 "
                                      "at its native 360x480, cityscapes-* and carla at "
                                      "512x1024 (half of Cityscapes' frames).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the initial weights.")] = 0,
    backbone_weights: Annotated[
        Path | None,
        typer.Option(**LOCAL, help="Local torchvision-format ResNet state dict (.safetensors "
                                   "or .pth)."),
    ] = None,
    sign_key: SignKeyOpt = None,
    compress: CompressOpt = None,
    force: ForceOpt = False,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Create the round-0 global checkpoint: model, label space, strategy and update codec
    of a federation."""
    from ..cloud.first_global import init_global
    from ..maths.labels import SPACES
    from ..models import MODELS
    from ..strategies import ALGORITHMS, make_strategy

    known_name("model", model, MODELS)
    known_name("label space", label_space, SPACES)
    known_name("strategy", strategy, ALGORITHMS)
    bound = None if max_weight is None else number("--max-weight", max_weight, 0.0, 1.0,
                                                   low_open=True)
    strat = make_strategy(strategy, weighting, {**({} if bound is None else {"max_weight": bound}),
        **key_values(param or []), **given_params(mu=mu, alpha=alpha, beta=beta,
                                             server_lr=server_lr)}, tiers)
    key = load_key(sign_key)
    res = init_global(out, model, label_space, strat,
                      parse_size(input_size) if input_size else None, seed, backbone_weights,
                      force, key, codec_option(compress))
    h = res.header
    emit(
        {"path": res.path, "sha256": res.sha256, "round": 0, "model": h.model.to_json(),
         "strategy": h.strategy.to_json()},
        as_json,
        f"wrote {res.path} (round 0, {h.model.name}, {h.model.num_classes} "
        f"classes, strategy {h.strategy.name}/{h.strategy.weighting})\n"
        f"sha256 {res.sha256}",
    )


def merge(
    edges: Annotated[list[PathOrURL], typer.Argument(**LOCS,
                                                     help="Edge checkpoints of one round.")],
    out: Annotated[PathOrURL, typer.Option("--out", **LOC, help="The global checkpoint to write.")],
    base: Annotated[
        PathOrURL | None,
        typer.Option(**LOC, help="The global checkpoint the edges started from: checked by "
                                 "sha256, needed by fedavgm, fednova, feddyn and scaffold, and "
                                 "what the update screen measures each edge's update against."),
    ] = None,
    trusted_keys: TrustedKeysOpt = None,
    max_update_ratio: Annotated[
        float, typer.Option(help="Refuse an edge whose update norm |edge - base| (without "
                                 "--base: its parameter norm |edge|) exceeds this many times "
                                 "the lower median of all the edges' (parameters, running "
                                 "means and running variances each by their own).")
    ] = 10.0,
    drop_outliers: Annotated[
        bool, typer.Option("--drop-outliers", help="Leave screened edges out (recorded in the "
                                                    "header) instead of refusing the merge.")
    ] = False,
    max_weight: Annotated[
        float | None, typer.Option(help="Cap any one edge's weight at W and renormalise the "
                                        "others.")
    ] = None,
    allow_shared_logs: Annotated[
        bool, typer.Option("--allow-shared-logs", help="Accept two edges that trained on the "
                                                        "same log (by sha256).")
    ] = False,
    sign_key: SignKeyOpt = None,
    force: ForceOpt = False,
    config: ConfigOpt = None,
    robust: RobustOpt = None,
    clip_factor: ClipFactorOpt = None,
    trim_beta: TrimBetaOpt = None,
    krum_f: KrumFOpt = None,
    krum_m: KrumMOpt = None,
    min_update_scale: MinUpdateScaleOpt = DEFAULT_MIN_UPDATE_SCALE,
    tensorboard: TensorboardOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Cloud aggregation: weight edge checkpoints (FedRC or the strategy's weighting) into
    the next global checkpoint. Each edge's claims are checked first (its statistics against
    its vehicles, its tensors against its model), and each edge's update (without --base:
    its parameters) is screened against the others'; with --trusted-keys every edge must be
    signed by its own registered key."""
    from ..cloud.cloud_round import MergeOptions
    from ..cloud.cloud_round import merge as do_merge

    opts = MergeOptions(base, force, load_key(sign_key), roster_from(trusted_keys),
                        max_update_ratio, drop_outliers, max_weight, allow_shared_logs,
                        tensorboard, min_update_scale,
                        robust_rule(robust, clip_factor, trim_beta, krum_f, krum_m))
    res = do_merge(list(edges), out, opts)
    warn(list(res.warnings))
    h = res.header
    lines = [f"wrote {res.path} (round {h.round}, strategy {h.strategy.name}, "
             f"weighting {h.strategy.weighting})"]
    lines.append(f"{'edge':<20} {'n':>7} {'mean':>9} {'var':>9} {'distance':>10} "
                 f"{'weight':>8} {'proportion':>10}")
    for c in h.children:
        lines.append(f"{c.id:<20} {c.n:>7} {c.mean:>9.4f} {c.var:>9.4f} "
                     f"{c.distance:>10.3e} {c.weight:>8.4f} {c.proportion:>10.4f}")
    emit_written(res, "cloud", lines, as_json)


cloud_app = typer.Typer(no_args_is_help=True, help="The cloud of a federation that runs "
                        "itself through a shared folder or bucket (formats/federation.md).")


@cloud_app.command("start")
def cloud_start(
    fed: FedArg,
    base: Annotated[PathOrURL, typer.Option("--base", **LOC, help="Round 0's global "
                                                                  "checkpoint (fedrc init).")],
    quorum: Annotated[int | None, typer.Option(help="Close a round as soon as K edges have "
                                                    "contributed (default: every edge on "
                                                    "the roster, or 2 without one).")] = None,
    deadline: Annotated[str | None, typer.Option(help="After this long (e.g. 6h) since the "
                                                      "previous round closed, close with "
                                                      "what arrived.")] = None,
    min_edges: Annotated[int, typer.Option(help="Edges a round needs to close at its "
                                                "deadline (or after refusals).")] = 1,
    rounds: Annotated[int | None, typer.Option(help="End the federation after this "
                                                    "round.")] = None,
    trusted_keys: TrustedKeysOpt = None,
    sign_key: SignKeyOpt = None,
    eval_logs: Annotated[list[PathOrURL] | None, typer.Option(
        "--eval-logs", **LOC, help="Labelled logs the cloud scores each new global on "
                                   "(repeatable); the metrics go into the round record.")
    ] = None,
    max_update_ratio: Annotated[float, typer.Option(help="merge's update screen.")] = 10.0,
    drop_outliers: Annotated[bool, typer.Option("--drop-outliers", help="Leave screened "
                                                "edges out instead of refusing them.")] = False,
    max_weight: Annotated[float | None, typer.Option(help="Cap any one edge's weight.")
                          ] = None,
    robust: RobustOpt = None,
    clip_factor: ClipFactorOpt = None,
    trim_beta: TrimBetaOpt = None,
    krum_f: KrumFOpt = None,
    krum_m: KrumMOpt = None,
    max_contributions: Annotated[int | None, typer.Option(
        help="Contributions a round looks at, at most (default: the roster's edges, or "
             "64 without one).")] = None,
    compress: CompressOpt = None,
    by_folder: Annotated[bool, typer.Option(
        "--by-folder", help="With --eval-logs: also score each immediate subfolder (a "
                            "city) as `fedrc evaluate --by-folder` does.")] = False,
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    device: DeviceOpt = "auto",
    as_json: JsonOpt = False,
) -> None:
    """Start a federation at FED: round 0's global (a copy of --base), and the manifest
    with the rules (signed with --sign-key; then every object is sealed by its writer and
    --trusted-keys names each party's key file). An existing federation is refused:
    starting again is a new FED. With --eval-logs, the base is scored on them first
    (--label-space and the topics as `fedrc evaluate` takes them, kept in the manifest):
    logs that cannot be scored are refused before the federation exists."""
    from ..cloud.runner import start_federation
    from ..formats.federation import EvalSettings, Rules
    from ..maths.labels import SPACES
    from ..maths.option_values import duration, integer

    roster = roster_from(trusted_keys)
    edges = None if roster is None else len(set(roster.fingerprints) - {"cloud"})
    rules = Rules(integer("--quorum", quorum if quorum is not None else (edges or 2), 1),
                  integer("--min-edges", min_edges, 1),
                  None if deadline is None else duration("--deadline", deadline),
                  None if rounds is None else integer("--rounds", rounds, 1),
                  number("--max-update-ratio", max_update_ratio, 0.0, low_open=True),
                  drop_outliers,
                  None if max_weight is None else number("--max-weight", max_weight, 0.0,
                                                         1.0, low_open=True),
                  robust_json(robust_rule(robust, clip_factor, trim_beta, krum_f, krum_m)),
                  integer("--max-contributions", max_contributions if max_contributions
                          is not None else (edges or 64), 1),
                  _codec_rule(compress))
    if by_folder and not eval_logs:
        raise UsageError("--by-folder needs --eval-logs")
    if label_space is not None:
        known_name("label space", label_space, SPACES)
    if not eval_logs and (label_space is not None or image_topic != "/camera/image"
                          or mask_topic != "/camera/labels"):
        raise UsageError("--label-space and the topics say how --eval-logs are read: give "
                         "--eval-logs")
    manifest = start_federation(fed, base, rules, roster, load_key(sign_key),
                                list(eval_logs or []), eval_by_folder=by_folder,
                                eval_settings=EvalSettings(label_space, image_topic,
                                                           mask_topic), device=device)
    emit({"federation": str(fed), "round": 0, "base_sha256": manifest.base_sha256,
          "rules": rules.to_json(), "signed": manifest.signer is not None}, as_json,
         f"started federation {fed}: round 0 is {manifest.base_sha256[:16]}..., quorum "
         f"{rules.quorum}" + (f", deadline {deadline}" if deadline else "")
         + (f", {rules.rounds} rounds" if rules.rounds else ""))


STATUS_PAGE_EVERY_S = 600.0  # the page rebuilt from every round at most this often (idle)


@cloud_app.command("run")
def cloud_run(
    fed: FedArg,
    sign_key: SignKeyOpt = None,
    device: DeviceOpt = "auto",
    once: OnceOpt = False,
    interval: IntervalOpt = 60.0,
    status_page: Annotated[bool, typer.Option(
        "--status-page", help="Write the status page into FED/status/ after each step that "
                              "closes a round, and at least every 10 minutes while polling "
                              "(it says when the cloud's step ran).")] = False,
    metrics_file: MetricsFileOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Close rounds as their quorum (or deadline) is met: merge exactly the edges that
    contributed, with merge's checks and screening, publish the next global, and record
    who was merged, refused or late. One line per action; stops when the federation ends,
    or at SIGTERM."""
    import time

    from ..cloud.runner import CloudAction, CloudOptions, cloud_step
    from ..federation.runner_loop import RunnerLoop
    from ..formats.federation import Layout, read_manifest
    from ..runtime.polling import poll

    number("--interval", interval, 0.0)
    opts = CloudOptions(load_key(sign_key), device)
    layout = Layout(storage.location(fed))
    manifest = read_manifest(layout)
    manifest.verify(str(layout.manifest), None)  # a manifest changed after signing: refused
    log = logging.getLogger("fedrc")
    last_page = [0.0]

    def say(action: CloudAction) -> None:
        log.info(f"{utc_now()} cloud {action.action}: {action.message}")

    def page(action: CloudAction, ended: float) -> None:
        if status_page and (action.action == "closed"
                            or ended - last_page[0] >= STATUS_PAGE_EVERY_S):
            last_page[0] = ended  # each page reads every round: not every poll
            from .watch import write_status_page

            write_status_page(fed, ended)

    def gauges(action: CloudAction, started: float, ended: float) -> list[Any]:
        from ..federation.metrics_file import cloud_gauges

        return cloud_gauges(fed, manifest, action, started, ended)

    def failing(f: Any) -> None:
        if status_page:
            from .watch import write_status_page

            write_status_page(fed, time.time(), (f.count, f.since, f.last.kind,
                                                 f.last.message))

    loop = RunnerLoop({"federation": str(fed)}, metrics_file,
                      lambda line: log.info(f"{utc_now()} cloud: {line}"), gauges, page,
                      failing)

    def step() -> CloudAction:
        return loop.run(lambda: cloud_step(fed, opts, say=lambda line: log.info(
            f"{utc_now()} cloud: {line}"), manifest=manifest))

    last = poll(step, lambda a: a.action == "federation-ended", once, interval, say)
    if as_json:
        emit(last.to_json(), True, "")


def _codec_rule(text: str | None) -> dict[str, object] | None:
    """``--compress`` as the manifest's rule (None: the base's codec, else none)."""
    codec = codec_option(text)
    return None if codec is None else codec.record()
