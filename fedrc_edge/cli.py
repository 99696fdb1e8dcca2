"""The `fedrc` command line: a thin layer over the library.

Exit status: 0 ok, 2 usage, 3 bad or inconsistent input (one `error:` line), 1 otherwise.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from . import __version__
from .errors import FedrcError, UsageError
from .files import storage
from .files.storage import PathOrURL

if TYPE_CHECKING:
    from .formats.checkpoint import Written
    from .strategies.robust import RobustRule

app = typer.Typer(
    add_completion=True,
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
    help="Hierarchical federated street-scene segmentation with FedRC weights.\n\n"
    "Vehicles record MCAP logs; each city's edge runs `fedrc ingest` to train and aggregate "
    "an edge checkpoint; the cloud runs `fedrc merge` to combine edges into the next global "
    "checkpoint. Every command reads files and writes files.",
)

def local_path(text: str) -> Path:
    """A command-line path that must be local (keys, configs, experiment folders): a URL
    here would silently become a mangled path (``s3://b/x`` -> ``s3:/b/x``)."""
    if storage.is_url(text):
        raise typer.BadParameter(f"{text}: give a local path (URLs are taken for logs and "
                                 "checkpoints only)")
    return Path(text)


LOCAL: dict[str, Any] = {"parser": local_path, "metavar": "<path>"}
LOCALS: dict[str, Any] = {"parser": local_path}  # arguments: named by their parameter
LOC: dict[str, Any] = {"parser": PathOrURL, "metavar": "<path|url>"}  # a path or a URL
LOCS: dict[str, Any] = {"parser": PathOrURL}  # arguments: named by their parameter
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document to stdout.")]
TensorboardOpt = Annotated[
    Path | None,
    typer.Option("--tensorboard", **LOCAL, help="Also write TensorBoard event files into "
                                                 "this folder (one run per edge round, the "
                                                 "cloud, or a simulated run; needs the "
                                                 "tensorboard extra).")]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", **LOCAL, help="TOML file setting any of this command's options (keys: "
                                  "their names with underscores, e.g. local_epochs = 2; paths "
                                  "relative to the file). Flags on the command line win; "
                                  "unknown keys are refused."),
]
ForceOpt = Annotated[bool, typer.Option("--force", help="Overwrite an existing output file.")]
RobustOpt = Annotated[
    str | None,
    typer.Option(help="A robust rule in place of the weighted mean (formats/strategies.md): "
                      "clip (each update to --clip-factor times the lower median update "
                      "norm, then weighted), median (weighted coordinate-wise), trimmed-mean "
                      "(--trim-beta of the values cut by count at each end, the rest "
                      "weighted) or multi-krum (--krum-f, --krum-m).")]
ClipFactorOpt = Annotated[float | None, typer.Option(
    help="--robust clip: the bound, in lower-median update norms (default 2).")]
TrimBetaOpt = Annotated[float | None, typer.Option(
    help="--robust trimmed-mean: the fraction cut at each end, in [0, 0.5) (default 0.25).")]
KrumFOpt = Annotated[int | None, typer.Option(
    help="--robust multi-krum: the liars tolerated, f (default 1).")]
KrumMOpt = Annotated[int | None, typer.Option(
    help="--robust multi-krum: the children kept, m (default n - f).")]
MinUpdateScaleOpt = Annotated[float, typer.Option(
    help="The smallest yardstick of the update screen and of the clip bound, as a fraction "
         "of the norm of the model started from: edges sending (nearly) nothing cannot "
         "make an honest edge look large.")]
SignKeyOpt = Annotated[
    Path | None,
    typer.Option("--sign-key", **LOCAL, help="Sign the checkpoint with this Ed25519 private key "
                                    "(from `fedrc keys new`)."),
]
TrustedKeysOpt = Annotated[
    Path | None,
    typer.Option("--trusted-keys", **LOCAL, help="Roster of trusted keys: a TOML file of ID = "
                                        "\"KEY.pub\" | \"sha256:HEX\", or a folder of ID.pub "
                                        "files. Unsigned or misattributed inputs are refused."),
]


def _sign_key(path: Path | None) -> Any:
    from .formats.signing import load_signing_key

    return load_signing_key(path) if path is not None else None


def _roster(path: Path | None) -> Any:
    from .formats.signing import load_roster

    return load_roster(path) if path is not None else None


def warn(lines: list[str]) -> None:
    """Warnings go to stderr (and a log file), one line each, whatever the output format."""
    import logging

    for line in lines:
        logging.getLogger("fedrc").warning(f"warning: {line}")


def emit(doc: Any, as_json: bool, human: str) -> None:
    """A command's report on stdout: JSON for scripts, else the human text."""
    if as_json:
        sys.stdout.write(json_text(doc) + "\n")
    else:
        sys.stdout.write(human.rstrip("\n") + "\n")


def json_text(doc: Any, depth: int = 3, indent: str = "") -> str:
    """JSON indented for the first ``depth`` levels and compact below, one element a line:
    json's indenting encoder is pure Python (40 us an element; a 250,000-vehicle header
    took 10 s), its compact one is C."""
    if depth == 0 or not isinstance(doc, (dict, list)) or not doc:
        return json.dumps(doc, allow_nan=False, separators=(", ", ": "))
    inner = indent + "  "
    if isinstance(doc, dict):
        items = [f"{inner}{json.dumps(str(k))}: {json_text(v, depth - 1, inner)}"
                 for k, v in doc.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    return "[\n" + ",\n".join(inner + json_text(v, depth - 1, inner) for v in doc) \
        + "\n" + indent + "]"


def emit_written(res: Written, node: str, lines: list[str], as_json: bool) -> None:
    """Report a checkpoint just written: its node's Gaussian below a table of children."""
    h = res.header
    assert h.stats is not None
    st = h.stats
    lines.append(f"{node}: n={st.n} mean={st.mean:.4f} var={st.var:.4f}")
    emit({"path": res.path, "sha256": res.sha256, "round": h.round, "stats": st.to_json(),
          "children": [c.to_json() for c in h.children]}, as_json, "\n".join(lines))


def _robust(rule: str | None, clip_factor: float | None, trim_beta: float | None,
            krum_f: int | None, krum_m: int | None) -> RobustRule | None:
    """The robust rule the options name; a parameter of another rule is wrong use."""
    from .strategies.robust import make_robust

    params = {"clip_factor": clip_factor, "trim_beta": trim_beta, "krum_f": krum_f,
              "krum_m": krum_m}
    if rule is None:
        given = [k for k, v in params.items() if v is not None]
        if given:
            raise UsageError(f"--{given[0].replace('_', '-')} needs --robust")
        return None
    return make_robust(rule, params)


def _robust_json(rule: RobustRule | None) -> dict[str, object] | None:
    return None if rule is None else rule.to_json()


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fedrc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only warnings and errors on "
                                                              "stderr (no progress).")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug messages on "
                                                                  "stderr too.")] = False,
    log_file: Annotated[
        Path | None, typer.Option("--log-file", **LOCAL,
                                  help="Also write every message and progress line, "
                                       "timestamped, to this file (FEDRC_LOG_FILE).")
    ] = None,
    storage_option: Annotated[
        list[str] | None,
        typer.Option("--storage-option", metavar="KEY=VALUE",
                     help="Option of the object store behind URL arguments (repeatable), as "
                          "its fsspec backend takes it, e.g. endpoint_url=http://host:9000 or "
                          "profile=NAME for s3://. Credentials also come from the standard "
                          "places (AWS_ACCESS_KEY_ID, AWS_ENDPOINT_URL, profiles).")
    ] = None,
) -> None:
    """fedrc: FedRC federated learning from vehicle logs to global checkpoints.

    Progress goes to stderr: a bar on a terminal, a plain line at most every 10 s elsewhere.
    FEDRC_LOG=DEBUG|INFO|WARNING|ERROR sets the stderr level; FEDRC_DEBUG=1 shows tracebacks.
    """
    from .runtime.progress import configure_logging

    if quiet and verbose:
        raise UsageError("--quiet and --verbose contradict each other")
    configure_logging(quiet, verbose, str(log_file) if log_file else None)
    if storage_option:
        storage.configure(_storage_options(storage_option))


def _storage_options(items: list[str]) -> dict[str, Any]:
    """KEY=VALUE pairs; values that read as JSON (true, 3, {...}) are taken as such, for
    backends that want a bool, a number or a nested mapping (client_kwargs)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--storage-option {item!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def known_name(kind: str, name: str | None, choices: Any) -> None:
    """A name typed on the command line that the tool does not know is wrong use (exit 2),
    as an unknown option is; the same name read from a file is bad input (exit 3)."""
    if name is not None and name not in choices:
        import difflib

        close = difflib.get_close_matches(name, list(choices), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UsageError(f"unknown {kind} {name!r}{hint}; choose one of {', '.join(choices)}")


def _given(**params: float | None) -> dict[str, float | None]:
    """Only the parameters the user set, so a strategy can refuse those it does not take."""
    return {k: v for k, v in params.items() if v is not None}


def _key_values(items: list[str]) -> dict[str, float | str]:
    """``--param KEY=VALUE`` pairs; a VALUE that reads as a number is one."""
    out: dict[str, float | str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--param wants KEY=VALUE, got {item!r}")
        try:
            out[key] = float(value)
        except ValueError:
            out[key] = value
    return out


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise UsageError(f"--input-size must look like HxW (e.g. 256x512), got {text!r}") from exc
    if h < 16 or w < 16 or h > 8192 or w > 8192:
        raise UsageError("--input-size sides must be between 16 and 8192")
    return h, w


@app.command()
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
        typer.Option(help="proportion | fedrc | uniform (default: the strategy's own)."),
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
    force: ForceOpt = False,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Create the round-0 global checkpoint: model, label space and strategy of a federation."""
    from .cloud.first_global import init_global
    from .maths.labels import SPACES
    from .models import MODELS
    from .strategies import ALGORITHMS, make_strategy

    known_name("model", model, MODELS)
    known_name("label space", label_space, SPACES)
    known_name("strategy", strategy, ALGORITHMS)
    strat = make_strategy(strategy, weighting, {
        **_key_values(param or []), **_given(mu=mu, alpha=alpha, beta=beta,
                                             server_lr=server_lr)}, tiers)
    key = _sign_key(sign_key)
    res = init_global(out, model, label_space, strat,
                      parse_size(input_size) if input_size else None, seed, backbone_weights,
                      force, key)
    h = res.header
    emit(
        {"path": res.path, "sha256": res.sha256, "round": 0, "model": h.model.to_json(),
         "strategy": h.strategy.to_json()},
        as_json,
        f"wrote {res.path} (round 0, {h.model.name}, {h.model.num_classes} "
        f"classes, strategy {h.strategy.name}/{h.strategy.weighting})\n"
        f"sha256 {res.sha256}",
    )


@app.command()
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
    min_update_scale: MinUpdateScaleOpt = 0.01,
    tensorboard: TensorboardOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Cloud aggregation: weight edge checkpoints (FedRC or the strategy's weighting) into
    the next global checkpoint. Each edge's claims are checked first (its statistics against
    its vehicles, its tensors against its model), and each edge's update (without --base:
    its parameters) is screened against the others'; with --trusted-keys every edge must be
    signed by its own registered key."""
    from .cloud.cloud_round import MergeOptions
    from .cloud.cloud_round import merge as do_merge

    opts = MergeOptions(base, force, _sign_key(sign_key), _roster(trusted_keys),
                        max_update_ratio, drop_outliers, max_weight, allow_shared_logs,
                        tensorboard, min_update_scale,
                        _robust(robust, clip_factor, trim_beta, krum_f, krum_m))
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


@app.command()
def inspect(
    file: Annotated[PathOrURL, typer.Argument(**LOCS,
                                              help="A .fedrc checkpoint or an .mcap vehicle log.")],
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    as_json: JsonOpt = False,
) -> None:
    """Show a checkpoint's header and signature, or a vehicle log's vehicle, topics, pairs
    and damage."""
    from .applications.inspect import inspect_file

    doc, human = inspect_file(file, _limits(max_pixels, max_chunk_bytes))
    emit(doc, as_json, human)


def _topics(image_topic: str, mask_topic: str) -> Any:
    from .vehicle_logs.reader import Topics

    return Topics(image_topic, mask_topic)


ImageTopicOpt = Annotated[str, typer.Option(help="Image topic in the logs.")]
MaxPixelsOpt = Annotated[
    int, typer.Option(help="Largest image or mask (width x height) decoded; larger frames "
                           "are skipped and counted.")
]
AllowSplitsOpt = Annotated[
    bool, typer.Option("--allow-splits", help="Read folders named test/, val/, holdout/ ... "
                                              "as vehicle logs (refused by default).")
]
MaxChunkOpt = Annotated[
    int, typer.Option(help="Largest MCAP chunk (bytes, compressed or not); a larger one is "
                           "damage and is skipped.")
]


def _limits(max_pixels: int, max_chunk_bytes: int) -> Any:
    from .vehicle_logs.limits import DecodeLimits

    if max_pixels < 1 or max_chunk_bytes < 1:
        raise UsageError("--max-pixels and --max-chunk-bytes must be positive")
    return DecodeLimits(max_chunk_bytes=max_chunk_bytes, max_pixels=max_pixels)

MaskTopicOpt = Annotated[str, typer.Option(help="Label-mask topic in the logs.")]
LabelSpaceOpt = Annotated[
    str | None,
    typer.Option(help="Label space of the masks (overrides the logs' fedrc metadata)."),
]


@app.command()
def stats(
    logdirs: Annotated[list[PathOrURL], typer.Argument(
        **LOCS, help="Log folders (one subfolder a vehicle).")],
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    workers: Annotated[int, typer.Option(help="Processes decoding logs in parallel.")] = 1,
    cache_dir: Annotated[
        PathOrURL | None, typer.Option(**LOC,
                                       help="Statistics cache (default ~/.cache/fedrc-edge).")
    ] = None,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Decode every log.")] = False,
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Gaussian statistics of each vehicle's labelled frames and the FedRC weights an edge
    would use, with every file's damage (truncation, lost chunks, skipped frames)."""
    from .edge.executors import make_executor
    from .maths.labels import SPACES
    from .runtime.progress import progress
    from .vehicle_logs.fleet import ReadOptions, default_cache_dir, find_logs, fleet_stats

    known_name("label space", label_space, SPACES)
    if workers < 1:
        raise UsageError("--workers must be at least 1")
    opts = ReadOptions(_topics(image_topic, mask_topic), label_space,
                       None if no_cache else (cache_dir or default_cache_dir()), workers,
                       _limits(max_pixels, max_chunk_bytes))
    total = len(find_logs(logdirs))
    ex = make_executor(executor, ray_address)
    try:
        with progress("fedrc stats", not as_json) as sink:
            sink.phase("statistics", total, "logs")
            fs = fleet_stats(logdirs, opts, progress=lambda f: sink.advance(
                1, storage.name(f.path)), executor=ex)
    finally:
        ex.close()
    doc = fs.to_json()
    lines = [f"{'vehicle':<16} {'n':>6} {'mean':>9} {'var':>9} {'distance':>10} {'weight':>8} "
             f"{'proportion':>10} {'skipped':>7} {'unlabeled':>9}"]
    for v in doc["vehicles"]:
        lines.append(f"{v['id']:<16} {v['n']:>6} {v['mean']:>9.4f} {v['var']:>9.4f} "
                     f"{v['distance']:>10.3e} {v['weight']:>8.4f} {v['proportion']:>10.4f} "
                     f"{v['skipped']:>7} {v['unlabeled']:>9}")
    e = doc["edge"]
    lines.append(f"edge: n={e['n']} mean={e['mean']:.4f} var={e['var']:.4f}")
    lines.append(VAR_NOTE)
    for v in doc["vehicles"]:
        for f in v["files"]:
            for d in f["damage"]:
                lines.append(f"damage: {f['path']} at byte {d['offset']}: {d['what']}")
            if f["skipped"]:
                why = "; ".join(f"{n}x {r}" for r, n in f["skip_reasons"].items())
                lines.append(f"skipped: {f['path']}: {f['skipped']} undecodable frames"
                             + (f" ({why})" if why else ""))
            if f["outside_labels"]:
                lines.append(f"labels: {f['path']}: {f['outside_labels']} mask pixels outside "
                             "the label space (ignored)")
    emit(doc, as_json, "\n".join(lines))


DeviceOpt = Annotated[str, typer.Option(help="auto (CUDA when present), cpu, cuda, cuda:N.")]
ExecutorOpt = Annotated[
    str, typer.Option(help="local (this process) or ray: vehicles (ingest) and log files "
                           "(stats) as Ray tasks; needs `pip install 'fedrc-edge[ray]'`.")]
RayAddressOpt = Annotated[
    str | None, typer.Option(help="With --executor ray: join this cluster (auto or "
                                  "HOST:PORT, as ray.init takes it); default: a fresh local "
                                  "Ray runtime of this command's own (never a cluster that "
                                  "RAY_ADDRESS or Ray's recorded-cluster file names).")]


VAR_NOTE = ("(var is the paper's delta^2: the variance of the mean of a node's images, "
            "sum(n_k^2 delta_k^2)/n^2, so it falls as a node pools more images and can lie "
            "below every child's)")


def metrics_lines(doc: dict[str, Any]) -> list[str]:
    def f(v: float | None) -> str:
        return "   n/a" if v is None else f"{v:6.2f}"

    lines = [f"{doc['frames']} frames ({doc['skipped']} skipped)",
             f"{'':<12} {'mIoU':>6} {'mPre':>6} {'mRec':>6} {'mF1':>6}"]
    for key, label in (("paper", "paper Eq.17"), ("dataset", "dataset")):
        d = doc[key]
        lines.append(f"{label:<12} {f(d['mIoU'])} {f(d['mPrecision'])} {f(d['mRecall'])} "
                     f"{f(d['mF1'])}  over {d['covers']['mIoU']} classes; mPre/mF1 with "
                     f"never-predicted classes left out: {f(d['mPrecision_literal']).strip()}"
                     f"/{f(d['mF1_literal']).strip()}")
    lines.append(f"{'class':<16} {'IoU(paper)':>10} {'IoU(data)':>10} {'F1(data)':>9}")
    for i, c in enumerate(doc["classes"]):
        p, d = doc["paper"]["per_class"], doc["dataset"]["per_class"]
        lines.append(f"{c:<16} {f(p['IoU'][i]):>10} {f(d['IoU'][i]):>10} {f(d['F1'][i]):>9}")
    return lines


def group_lines(doc: dict[str, Any]) -> list[str]:
    """The per-folder table of `evaluate --by-folder`, and the worst folder per metric."""
    def f(v: float | None) -> str:
        return "     -" if v is None else f"{v:6.2f}"

    lines = [f"{'folder':<20} {'frames':>6} {'mIoU':>6} {'mF1':>6} {'mIoU':>6} {'mF1':>6}"
             "   (paper | dataset)"]
    for name, g in doc["groups"].items():
        lines.append(f"{name:<20} {g['frames']:>6} {f(g['paper']['mIoU'])} "
                     f"{f(g['paper']['mF1'])} {f(g['dataset']['mIoU'])} "
                     f"{f(g['dataset']['mF1'])}")
    for definition in ("paper", "dataset"):
        worst = doc["worst"][definition]
        lines.append(f"worst ({definition}): " + ", ".join(
            f"{metric} {w['value']:.2f} in {w['group']}" for metric, w in worst.items()))
    return lines


@app.command()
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
    from .edge.edge_round import IngestOptions
    from .edge.edge_round import ingest as do_ingest
    from .edge.executors import make_executor
    from .edge.training import TrainConfig
    from .maths.labels import SPACES
    from .runtime.progress import progress
    from .vehicle_logs.fleet import ReadOptions, default_cache_dir

    known_name("label space", label_space, SPACES)
    size = parse_size(input_size) if input_size else None  # None: the base's
    cfg = TrainConfig(size, batch_size, lr, (0.9, 0.999), weight_decay,
                      local_epochs, local_steps, flip, crop, cache_frames, optimizer)
    opts = IngestOptions(edge_id, cfg, edge_rounds, seed, device, state_dir,
                         ReadOptions(_topics(image_topic, mask_topic), label_space,
                                     stats_cache or default_cache_dir(),
                                     limits=_limits(max_pixels, max_chunk_bytes)), force,
                         _sign_key(sign_key), _roster(trusted_keys), allow_splits=allow_splits,
                         allow_label_loss=allow_label_loss, tensorboard=tensorboard,
                         strategy=strategy, weighting=weighting,
                         robust=_robust(robust, clip_factor, trim_beta, krum_f, krum_m))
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


@app.command()
def evaluate(
    checkpoint: Annotated[PathOrURL, typer.Argument(**LOCS, help="A .fedrc checkpoint.")],
    logdirs: Annotated[list[PathOrURL], typer.Argument(**LOCS, help="Labelled test log folders.")],
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    device: DeviceOpt = "auto",
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    confusion: Annotated[
        Path | None, typer.Option("--confusion", **LOCAL, help="Also draw the confusion matrix, "
                                                      "normalised per ground-truth class, as "
                                                      "a PNG.")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing --confusion "
                                                        "PNG.")] = False,
    trusted_keys: TrustedKeysOpt = None,
    by_folder: Annotated[bool, typer.Option(
        "--by-folder", help="Also score each immediate subfolder of each log folder (a city "
                            "or a sequence) as its own group, and name the worst.")] = False,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """mIoU, mPrecision, mRecall and mF1 in percent, overall and per class: the paper's
    per-image means (Eq. 17) and the standard dataset-level confusion-matrix figures. A
    signed checkpoint whose signature fails is refused."""
    from .applications.evaluation import evaluate as do_eval
    from .files.guards import check_output
    from .runtime.progress import progress
    from .vehicle_logs.fleet import find_logs

    if confusion is not None:
        check_output(confusion, [checkpoint, *logdirs], force, "--confusion")

    with progress("fedrc evaluate", not as_json) as sink:
        sink.phase("evaluation", len(find_logs(logdirs)), "logs")
        doc = do_eval(checkpoint, logdirs, label_space, device, _topics(image_topic, mask_topic),
                      progress=lambda note: sink.advance(1, storage.name(note)),
                      limits=_limits(max_pixels, max_chunk_bytes), roster=_roster(trusted_keys),
                      by_folder=by_folder)
    lines = metrics_lines(doc)
    if by_folder:
        lines += group_lines(doc)
    if confusion is not None:
        from .experiments.report import plot_confusion

        plot_confusion(doc["confusion"], doc["classes"], confusion,
                       f"{storage.name(storage.location(checkpoint))}: confusion over "
                       f"{doc['frames']} frames")
        doc["confusion_png"] = str(confusion)
        lines.append(f"confusion matrix: {confusion}")
    emit(doc, as_json, "\n".join(lines))


@app.command()
def predict(
    checkpoint: Annotated[PathOrURL, typer.Argument(**LOCS, help="A .fedrc checkpoint.")],
    logdirs: Annotated[list[PathOrURL], typer.Argument(**LOCS,
                                                       help="Log folders (or .mcap files).")],
    out: Annotated[PathOrURL, typer.Option("--out", **LOC, help="The prediction MCAP to write.")],
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    device: DeviceOpt = "auto",
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    force: ForceOpt = False,
    trusted_keys: TrustedKeysOpt = None,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run the model over the logs and write an MCAP that Foxglove opens as is: the camera
    image, the predicted class ids (mono8), a colour overlay, and where a mask exists the
    ground truth, an error image (green right, red wrong) and the frame's metrics, on the
    input's timestamps."""
    from .applications.prediction import PredictOptions
    from .applications.prediction import predict as do_predict
    from .runtime.progress import progress
    from .vehicle_logs.fleet import find_logs

    opts = PredictOptions(label_space, device, _topics(image_topic, mask_topic),
                          _limits(max_pixels, max_chunk_bytes), force,
                          _roster(trusted_keys))
    with progress("fedrc predict", not as_json) as sink:
        sink.phase("prediction", len(find_logs(logdirs)), "logs")
        res = do_predict(checkpoint, logdirs, out, opts,
                         progress=lambda n: sink.advance(1, storage.name(n)))
    if res.unscored:
        warn([f"{res.unscored} labelled frame(s) have masks in a label space the model does "
              "not predict: predicted, not scored"])
    emit(res.to_json(), as_json, f"wrote {res.path}: {res.frames} frames ({res.labelled} "
         "with ground truth); open it in Foxglove\n" + "\n".join(
             f"  {k:<13} {t}" for k, t in res.topics.items()))


@app.command()
def demo(
    out: Annotated[
        Path | None, typer.Option(**LOCAL, help="Folder for the demo's files (default: a new "
                                          "temporary folder).")
    ] = None,
    rounds: Annotated[int, typer.Option(help="Rounds of ingest + merge.")] = 3,
    device: DeviceOpt = "auto",
    as_json: JsonOpt = False,
) -> None:
    """The whole loop on the bundled example logs: init, ingest on two cities, merge,
    evaluate; about 5 s on 2 idle CPU cores, once installed."""
    from .experiments.demo import run_demo

    if rounds < 1:
        raise UsageError("--rounds must be at least 1")
    if out is not None and out.exists() and any(out.iterdir()):
        raise FedrcError(f"{out} is not empty; the demo writes into a new or empty folder")
    def say(line: str) -> None:
        if not as_json:
            sys.stdout.write(line + "\n")

    doc = run_demo(out, rounds, say, device)
    if as_json:
        emit(doc, True, "")


@app.command("import")
def import_(
    dataset: Annotated[str, typer.Argument(help="camvid | cityscapes | carla")],
    src: Annotated[Path, typer.Argument(**LOCALS, help="The dataset's folder, in its released "
                                                      "layout.")],
    out: Annotated[Path, typer.Option("--out", **LOCAL, help="Folder for the vehicle logs.")],
    partition: Annotated[
        Path | None, typer.Option(**LOCAL, help="TOML partition overriding the default one.")
    ] = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Turn a public dataset into vehicle logs: one folder per edge (city), one subfolder per
    vehicle, plus a held-out test folder; image bytes are carried over unchanged."""
    from .importers.camvid import import_camvid
    from .importers.carla import import_carla
    from .importers.cityscapes import import_cityscapes

    importers = {"camvid": import_camvid, "cityscapes": import_cityscapes,
                 "carla": import_carla}
    if dataset not in importers:
        raise UsageError(f"unknown dataset {dataset!r}; choose camvid, cityscapes or carla")
    if partition is not None:  # a misspelt key is found before any frame is read
        from .importers import read_partition_file

        read_partition_file(partition)
    if not src.is_dir():
        raise FedrcError(f"{src}: no such folder")
    doc = importers[dataset](src, out, partition, force)
    lines = [f"imported {doc['frames']} frames into {out}"]
    for edge, vs in doc["edges"].items():
        lines.append(f"  edge {edge}: " + ", ".join(f"{v} ({n})" for v, n in vs.items()))
    lines.append("  test: " + ", ".join(f"{g} ({n})" for g, n in doc["test"].items()))
    emit(doc, as_json, "\n".join(lines))


@app.command()
def simulate(
    experiment: Annotated[Path, typer.Argument(**LOCALS, help="EXPERIMENT.toml (see examples/).")],
    device: Annotated[str | None, typer.Option(help="Override the experiment's device.")] = None,
    shard: Annotated[
        str, typer.Option(help="K/N: run the K-th of every N runs, so that N processes share "
                               "the machine and the output folder (e.g. 2 one-thread shards "
                               "on 2 cores, OMP_NUM_THREADS=1).")
    ] = "1/1",
    config: ConfigOpt = None,
    tensorboard: TensorboardOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run strategies x seeds x rounds of init, ingest per edge, merge and evaluate through
    the same files and code as those commands; resumable; writes metrics.csv and the report."""
    from .experiments.simulation import simulate as run_sim

    try:
        k, n = (int(v) for v in shard.split("/"))
    except ValueError as exc:
        raise UsageError(f"--shard wants K/N, got {shard!r}") from exc

    def say(line: str) -> None:
        sys.stderr.write(line + "\n")

    doc = run_sim(experiment, say, device, (k, n), tensorboard)
    emit(doc, as_json, f"metrics: {doc['metrics']}\nreport: {doc['report']['markdown']}\n"
         f"{doc['seconds']:.0f} s")


@app.command()
def report(
    out: Annotated[Path, typer.Argument(**LOCALS, help="A simulate output folder.")],
    as_json: JsonOpt = False,
) -> None:
    """Rebuild the report (curves, rounds-to-target, final table, Gaussians) from
    metrics.csv."""
    from .experiments.report import write_report

    doc = write_report(out)
    emit(doc, as_json, f"report: {doc['markdown']}")


@app.command()
def models(as_json: JsonOpt = False) -> None:
    """List the models with their parameter counts."""
    from .models import MODELS

    rows = [{"name": spec.name, "backbone": spec.backbone, "parameters": spec.parameters,
             "summary": spec.summary} for spec in MODELS.values()]
    human = "\n".join(f"{r['name']:<26} {r['parameters']:>11,} params  {r['summary']}"
                      for r in rows) + "\n(parameter counts with 19 classes)"
    emit({"models": rows}, as_json, human)


@app.command()
def strategies(as_json: JsonOpt = False) -> None:
    """List the federated algorithms: parameters (default and range), default weighting,
    the tiers their server rule can act at, and the state they keep."""
    from .strategies import ALGORITHMS

    rows: list[dict[str, Any]] = []
    for cls in ALGORITHMS.values():
        s = cls()
        rows.append({
            "name": cls.name, "summary": cls.summary, "reference": cls.reference,
            "weighting": cls.default_weighting, "tiers": cls.default_tiers,
            "tier_choices": list(cls.tier_choices),
            "params": [{"name": p.name, "default": p.default, "range": p.range_text(),
                        "help": p.help} for p in cls.params],
            "state": {"vehicle": list(cls.vehicle_state), "edge": list(s.node_state("edge")),
                      "cloud": list(s.node_state("cloud")), "upward": list(s.upward())}})
    lines = []
    for r in rows:
        tiers = f", server rule at {r['tiers']} ({' | '.join(r['tier_choices'])})" \
            if r["tiers"] else ""
        lines.append(f"{r['name']:<9} {r['summary']}  [weighting {r['weighting']}{tiers}]")
        lines += [f"          {p['name']} = {p['default']} in {p['range']}: {p['help']}"
                  for p in r["params"]]
    human = "\n".join(lines)
    emit({"strategies": rows}, as_json, human)


@app.command()
def export(
    checkpoint: Annotated[PathOrURL, typer.Argument(**LOCS,
                                                    help="A global (or edge) .fedrc checkpoint.")],
    onnx: Annotated[
        PathOrURL | None, typer.Option("--onnx", **LOC,
                                       help="Write the model as ONNX (needs the onnx "
                                                 "extra).")
    ] = None,
    torchscript: Annotated[
        PathOrURL | None, typer.Option("--torchscript", **LOC,
                                       help="Write the model as TorchScript.")
    ] = None,
    force: ForceOpt = False,
    trusted_keys: TrustedKeysOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """The model a vehicle runs: ONNX (or TorchScript) with its preprocessing (input size,
    mean/std, label space and classes) recorded in the file's metadata. This is how the
    global model goes back to the fleet; a signed checkpoint whose signature fails is
    refused."""
    from .applications.model_export import export as do_export

    res = do_export(checkpoint, onnx, torchscript, force, _roster(trusted_keys))
    m = res.metadata
    lines = [f"wrote {p}" for p in (res.onnx, res.torchscript) if p]
    lines.append(f"  {m['fedrc.model']}, input {m['fedrc.input_size']} RGB, mean "
                 f"{m['fedrc.mean']}, std {m['fedrc.std']}, label space {m['fedrc.label_space']}")
    emit(res.to_json(), as_json, "\n".join(lines))


cloud_app = typer.Typer(no_args_is_help=True, help="The cloud of a federation that runs "
                        "itself through a shared folder or bucket (formats/federation.md).")
edge_app = typer.Typer(no_args_is_help=True, help="An edge of a federation that runs itself "
                       "through a shared folder or bucket (formats/federation.md).")
app.add_typer(cloud_app, name="cloud")
app.add_typer(edge_app, name="edge")
OnceOpt = Annotated[bool, typer.Option("--once", help="Do at most one step, then exit (for "
                                                       "cron or a Kubernetes CronJob).")]
IntervalOpt = Annotated[float, typer.Option(help="Seconds between polls when not --once.")]
FedArg = Annotated[PathOrURL, typer.Argument(**LOCS, help="The federation: a folder (a "
                                                          "shared mount) or a URL prefix.")]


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
    by_folder: Annotated[bool, typer.Option(
        "--by-folder", help="With --eval-logs: also score each immediate subfolder (a "
                            "city) as `fedrc evaluate --by-folder` does.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Start a federation at FED: round 0's global (a copy of --base), and the manifest
    with the rules (signed with --sign-key; then every object is sealed by its writer and
    --trusted-keys names each party's key file). An existing federation is refused:
    starting again is a new FED."""
    from .cloud.runner import start_federation
    from .formats.federation import Rules
    from .maths.option_values import duration, integer, number

    roster = _roster(trusted_keys)
    edges = None if roster is None else len(set(roster.fingerprints) - {"cloud"})
    rules = Rules(integer("--quorum", quorum if quorum is not None else (edges or 2), 1),
                  integer("--min-edges", min_edges, 1),
                  None if deadline is None else duration("--deadline", deadline),
                  None if rounds is None else integer("--rounds", rounds, 1),
                  number("--max-update-ratio", max_update_ratio, 0.0, low_open=True),
                  drop_outliers,
                  None if max_weight is None else number("--max-weight", max_weight, 0.0,
                                                         1.0, low_open=True),
                  _robust_json(_robust(robust, clip_factor, trim_beta, krum_f, krum_m)),
                  integer("--max-contributions", max_contributions if max_contributions
                          is not None else (edges or 64), 1))
    if by_folder and not eval_logs:
        raise UsageError("--by-folder needs --eval-logs")
    manifest = start_federation(fed, base, rules, roster, _sign_key(sign_key),
                                list(eval_logs or []), eval_by_folder=by_folder)
    emit({"federation": str(fed), "round": 0, "base_sha256": manifest.base_sha256,
          "rules": rules.to_json(), "signed": manifest.signer is not None}, as_json,
         f"started federation {fed}: round 0 is {manifest.base_sha256[:16]}..., quorum "
         f"{rules.quorum}" + (f", deadline {deadline}" if deadline else "")
         + (f", {rules.rounds} rounds" if rules.rounds else ""))


STATUS_PAGE_EVERY_S = 600.0  # the page rebuilt from every round at most this often (idle)
MetricsFileOpt = Annotated[PathOrURL | None, typer.Option(
    "--metrics-file", **LOC, help="After every step, write its state in Prometheus' text "
                                  "format here (for the node exporter's textfile "
                                  "collector).")]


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

    from .cloud.runner import CloudAction, CloudOptions, cloud_step
    from .formats.federation import Layout, read_manifest
    from .maths.option_values import number
    from .runtime.polling import poll

    number("--interval", interval, 0.0)
    opts = CloudOptions(_sign_key(sign_key), device)
    layout = Layout(storage.location(fed))
    manifest = read_manifest(layout)
    manifest.verify(str(layout.manifest), None)  # a manifest changed after signing: refused
    log = logging.getLogger("fedrc")
    last_page = [0.0]

    def say(action: CloudAction) -> None:
        log.info(f"{_utc_now()} cloud {action.action}: {action.message}")

    def step() -> CloudAction:
        started = time.time()
        action = cloud_step(fed, opts, say=lambda line: log.info(
            f"{_utc_now()} cloud: {line}"), manifest=manifest)
        ended = time.time()
        if status_page and (action.action == "closed"
                            or ended - last_page[0] >= STATUS_PAGE_EVERY_S):
            _write_status_page(fed, ended)  # each page reads every round: not every poll
            last_page[0] = ended
        if metrics_file is not None:
            from .federation.metrics_file import cloud_gauges, write_metrics

            write_metrics(metrics_file, cloud_gauges(fed, manifest, action, started, ended))
        return action

    last = poll(step, lambda a: a.action == "federation-ended", once, interval, say)
    if as_json:
        emit(last.to_json(), True, "")


@cloud_app.command("policy")
def cloud_policy(
    fed: FedArg,
    trusted_keys: Annotated[Path, typer.Option("--trusted-keys", **LOCAL, help="The "
                                               "federation's roster (the cloud and every "
                                               "edge).")],
    principal: Annotated[list[str] | None, typer.Option(
        "--principal", help="ID=ARN: the AWS principal of a party (repeatable; default "
                            "arn:aws:iam::ACCOUNT-ID:user/fedrc-ID).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Print what each party may do at the store: for s3:// the bucket policy (one
    statement per principal) and each principal's IAM policy, where the cloud writes
    everything and edge ID writes only its own contributions; for a folder, the owner and
    mode of each folder. Apply them with your store's tools."""
    from .cloud.store_policy import store_policy

    principals = {}
    for item in principal or []:
        ident, sep, arn = item.partition("=")
        if not sep or not ident or not arn:
            raise UsageError(f"--principal {item!r}: expected ID=ARN")
        principals[ident] = arn
    roster = _roster(trusted_keys)
    assert roster is not None
    doc = store_policy(str(fed), sorted(roster.fingerprints), principals).to_json()
    if as_json or doc["bucket_policy"] is not None:
        emit(doc, True, "")
        return
    emit(doc, False, "\n".join(f"{r['path']:<60} owner {r['owner']:<16} mode {r['mode']}  "
                               f"# {r['why']}" for r in doc["folders"]))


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
    import time

    from .edge.edge_round import IngestOptions
    from .edge.executors import make_executor
    from .edge.runner import EdgeAction, edge_step
    from .edge.training import TrainConfig
    from .formats.federation import Layout, read_manifest
    from .maths.labels import SPACES
    from .maths.option_values import number
    from .runtime.polling import poll
    from .runtime.progress import progress
    from .vehicle_logs.fleet import ReadOptions, default_cache_dir

    known_name("label space", label_space, SPACES)
    number("--interval", interval, 0.0)
    cfg = TrainConfig(None, batch_size, lr, local_epochs=local_epochs,
                      local_steps=local_steps)
    opts = IngestOptions(edge_id, cfg, edge_rounds, seed, device, state_dir,
                         ReadOptions(label_space=label_space,
                                     cache_dir=stats_cache or default_cache_dir()),
                         sign_key=_sign_key(sign_key), roster=_roster(trusted_keys),
                         allow_splits=allow_splits)
    layout = Layout(storage.location(fed))
    manifest = read_manifest(layout)
    manifest.verify(str(layout.manifest), opts.roster)
    log = logging.getLogger("fedrc")

    def say(action: EdgeAction) -> None:
        log.info(f"{_utc_now()} edge {edge_id} {action.action}: {action.message}")

    ex = make_executor(executor, ray_address)
    try:
        with progress(f"fedrc edge run {edge_id}", not as_json) as sink:
            def step() -> EdgeAction:
                started = time.time()
                action = edge_step(fed, logdirs, replace(opts, executor=ex), sink, manifest,
                                   lambda line: log.info(f"{_utc_now()} edge {edge_id}: "
                                                         f"{line}"))
                if metrics_file is not None:
                    from .federation.metrics_file import edge_gauges, write_metrics

                    write_metrics(metrics_file, edge_gauges(fed, edge_id, action, started,
                                                            time.time()))
                return action

            last = poll(step, lambda a: a.action == "federation-ended", once, interval, say)
    finally:
        ex.close()
    if as_json:
        emit(last.to_json(), True, "")


def _write_status_page(fed: PathOrURL, when: float) -> None:
    """The status page into FED/status/ (the cloud's to write)."""
    from .federation.page import render, write
    from .federation.status import federation_status

    write(storage.join(storage.location(fed), "status"),
          render(federation_status(fed), when, "the cloud's step (fedrc cloud run)"))


def _utc_now() -> str:
    """The time a runner's log line starts with (UTC, seconds)."""
    import time

    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


@app.command("status")
def status(
    fed: FedArg,
    trusted_keys: TrustedKeysOpt = None,
    html_dir: Annotated[PathOrURL | None, typer.Option(
        "--html", **LOC, help="Also write the status page: DIR/index.html and its "
                              "pictures (static, offline, no script).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """The federation at a glance: its rules and whom it trusts, the current round, per
    round the global's sha256, each edge's status (merged, refused, late, pending) and
    weight, and every foreign object its readers ignored. With --trusted-keys, a manifest
    that is not the cloud's is refused, as the edges refuse it."""
    import time

    from .federation.page import render, write
    from .federation.status import federation_status, status_lines

    doc = federation_status(fed, _roster(trusted_keys))
    if html_dir is not None:
        write(storage.location(html_dir), render(doc, time.time(), "fedrc status"))
    emit(doc, as_json, "\n".join(status_lines(doc)))


keys_app = typer.Typer(no_args_is_help=True, help="Ed25519 keys for signing checkpoints.",
                       context_settings={"help_option_names": ["-h", "--help"]})
app.add_typer(keys_app, name="keys")


@keys_app.command("new")
def keys_new(
    out: Annotated[Path, typer.Option("--out", **LOCAL, help="DIR/NAME: writes NAME.key (private, "
                                                    "mode 0600) and NAME.pub.")],
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Make a key pair: the private key signs (--sign-key); the public key goes into the
    other side's roster (--trusted-keys)."""
    from .formats.signing import new_key_pair

    key, pub, fp = new_key_pair(out, force)
    emit({"private": str(key), "public": str(pub), "fingerprint": f"sha256:{fp}"}, as_json,
         f"wrote {key} (private, keep it secret) and {pub}\nfingerprint sha256:{fp}")


@keys_app.command("show")
def keys_show(
    file: Annotated[Path, typer.Argument(**LOCALS, help="A .pub or .key file.")],
    as_json: JsonOpt = False,
) -> None:
    """Print a key's fingerprint (what `inspect` shows for a signed checkpoint)."""
    from .formats.signing import fingerprint, load_public_key

    fp = fingerprint(load_public_key(file))
    emit({"path": str(file), "fingerprint": f"sha256:{fp}"}, as_json, f"sha256:{fp}  {file}")


ROOT_OPTIONS_WITH_VALUE = ("--log-file", "--storage-option")
CONFIGURABLE = ("init", "ingest", "merge", "stats", "evaluate", "predict", "simulate", "edge")


def _config_defaults(argv: list[str]) -> tuple[list[str], dict[str, Any] | None]:
    """``--config FILE`` of a configurable command, taken out of the arguments and turned
    into that command's defaults (click's default_map), so that flags still win."""
    i = 0
    while i < len(argv) and argv[i].startswith("-"):
        i += 2 if argv[i] in ROOT_OPTIONS_WITH_VALUE else 1
    if i >= len(argv) or argv[i] not in CONFIGURABLE:
        return argv, None
    command, rest = argv[i], argv[i + 1:]
    ends = rest.index("--") if "--" in rest else len(rest)
    given = [t for t in rest[:ends] if t == "--config" or t.startswith("--config=")]
    if len(given) > 1:
        raise UsageError("--config is given more than once; give one config file")
    for j, token in enumerate(rest):
        if token == "--":
            break
        if token == "--config" or token.startswith("--config="):
            path = token.split("=", 1)[1] if "=" in token else (
                rest[j + 1] if j + 1 < len(rest) else "")
            if not path:
                raise UsageError("--config needs a file")
            drop = 1 if "=" in token else 2
            from .files.config_files import command_defaults

            commands: dict[str, Callable[..., Any]] = {
                "init": init, "ingest": ingest, "merge": merge, "stats": stats,
                "evaluate": evaluate, "predict": predict, "simulate": simulate,
                "edge": edge_run}
            fn = commands[command]
            defaults: dict[str, Any] = command_defaults(fn, path)
            if command == "edge":  # `edge run`: the map nests under the group
                if not rest or rest[0] != "run":
                    raise UsageError("--config is taken by `fedrc edge run`")
                defaults = {"run": defaults}
            return argv[: i + 1] + rest[:j] + rest[j + drop:], {command: defaults}
    return argv, None


def main(argv: list[str] | None = None) -> int:
    """Entry point: maps errors to exit statuses and one-line messages."""
    from .formats.provenance import set_command
    from .runtime.interrupts import Stopped

    args = list(sys.argv[1:] if argv is None else argv)
    set_command(args)
    try:
        args, defaults = _config_defaults(args)
        # standalone: usage errors print and exit 2
        app(args=args, prog_name="fedrc", default_map=defaults)
    except SystemExit as exc:
        if _interrupted(exc):  # typer turns Ctrl-C into a silent exit 130
            raise KeyboardInterrupt from None
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except Stopped:
        sys.stderr.write("stopped: SIGTERM; whatever was being written was not published; "
                         "run the same command again to resume\n")
        return 143
    except FedrcError as exc:
        sys.stderr.write(f"error: {one_line(str(exc))}\n")
        return exc.exit_code
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename else ""
        sys.stderr.write(f"error: {exc.strerror or exc}{where}\n")
        return 3
    except Exception as exc:  # anything unexpected: one line, traceback on request
        if os.environ.get("FEDRC_DEBUG"):
            raise
        store = storage.backend_error(exc)
        if store is not None:  # credentials, endpoint, permissions: the user's to fix
            sys.stderr.write(f"error: {store}\n")
            return 3
        sys.stderr.write(f"error: internal error ({type(exc).__name__}: "
                         f"{one_line(str(exc))}); set FEDRC_DEBUG=1 for a traceback\n")
        return 1
    return 0


MAX_ERROR_CHARS = 2000


def one_line(message: str, limit: int = MAX_ERROR_CHARS) -> str:
    """An error message as one line of at most about ``limit`` characters: a message that
    quotes a hostile file's field (50 MB of it, or a newline) must not flood a log."""
    text = message.replace("\r", "\\r").replace("\n", "\\n")
    if len(text) <= limit:
        return text
    keep = limit // 2
    return f"{text[:keep]} ... ({len(text) - 2 * keep} characters left out) ... {text[-keep:]}"


def _interrupted(exc: BaseException) -> bool:
    """The exception was caused, at any depth, by a KeyboardInterrupt."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


INTERRUPTED = {
    "simulate": "interrupted: the rounds finished so far are kept; run the same command "
                "again to resume",
}


def run() -> None:
    """The console script: ``main``, with Ctrl-C as one line and an end by SIGINT (status 130
    in a shell; see ``interrupts``). (``main`` itself re-raises KeyboardInterrupt, so a
    caller's own Ctrl-C, pytest's say, is not swallowed.)"""
    from .runtime.interrupts import end_by_sigint, record_interrupts

    record_interrupts()
    try:
        code = main()
    except KeyboardInterrupt:
        said = next((INTERRUPTED[a] for a in sys.argv[1:] if a in INTERRUPTED),
                    "interrupted: nothing written; run the same command again to start over")
        sys.stderr.write(said + "\n")
        end_by_sigint()
        code = 130
    sys.exit(code)


if __name__ == "__main__":
    run()
