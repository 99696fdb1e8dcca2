"""What every command shares: option types (paths or URLs, the robust rules' options,
the keys), how a command reports (JSON or text on stdout, warnings on stderr) and how an
error becomes an exit status and one line (0 ok, 2 usage, 3 bad input, 1 our bug)."""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypedDict

import typer

from ..errors import UsageError
from ..files import storage
from ..files.storage import PathOrURL

if TYPE_CHECKING:
    from ..codecs import Codec
    from ..formats.checkpoint import Written
    from ..strategies.robust import RobustRule


def local_path(text: str) -> Path:
    """A command-line path that must be local (keys, configs, experiment folders): a URL
    here would silently become a mangled path (``s3://b/x`` -> ``s3:/b/x``)."""
    if storage.is_url(text):
        raise typer.BadParameter(f"{text}: give a local path (URLs are taken for logs and "
                                 "checkpoints only)")
    return Path(text)


class PathKind(TypedDict, total=False):
    """How typer parses a path argument or option, and what --help calls it."""

    parser: Callable[[str], Any]
    metavar: str


LOCAL = PathKind(parser=local_path, metavar="<path>")
LOCALS = PathKind(parser=local_path)  # arguments: named by their parameter
LOC = PathKind(parser=PathOrURL, metavar="<path|url>")  # a path or a URL
LOCS = PathKind(parser=PathOrURL)  # arguments: named by their parameter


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


ImageTopicOpt = Annotated[str, typer.Option(help="Image topic in the logs.")]


MaskTopicOpt = Annotated[str, typer.Option(help="Label-mask topic in the logs.")]


LabelSpaceOpt = Annotated[
    str | None,
    typer.Option(help="Label space of the masks (overrides the logs' fedrc metadata)."),
]


MaxPixelsOpt = Annotated[
    int, typer.Option(help="Largest image or mask (width x height) decoded; larger frames "
                           "are skipped and counted.")
]


AllowSplitsOpt = Annotated[
    bool, typer.Option("--allow-splits", help="Read folders named test/, val/, holdout/ ... "
                                              "as vehicle logs (refused by default).")
]


MaxChunkOpt = Annotated[
    int, typer.Option(help="Largest MCAP chunk, as its records' uncompressed bytes (the "
                           "same for every compression); a larger one is damage and is "
                           "skipped.")
]


DeviceOpt = Annotated[str, typer.Option(help="auto (CUDA when present), cpu, cuda, cuda:N.")]


CompressOpt = Annotated[
    str | None,
    typer.Option(metavar="CODEC",
                 help="How updates are stored (formats/codecs.md): none, f16, bf16, "
                      "int8[:block=256] or topk[:k=0.01,values=f16|int8]; see `fedrc "
                      "strategies`. Lossy codecs keep what they drop for the next round "
                      "(--state-dir). int8 moves 3.4-3.9x fewer bytes at no cost in rounds "
                      "on CamVid (docs/results/codecs.md). Default: the base's, else none.")]


def codec_option(text: str | None) -> Codec | None:
    """``--compress``'s codec (None when not given)."""
    if text is None:
        return None
    from ..codecs import parse_codec

    return parse_codec(text)


ExecutorOpt = Annotated[
    str, typer.Option(help="local (this process) or ray: vehicles (ingest) and log files "
                           "(stats) as Ray tasks; needs `pip install 'fedrc-edge[ray]'`.")]


RayAddressOpt = Annotated[
    str | None, typer.Option(help="With --executor ray: join this cluster (auto or "
                                  "HOST:PORT, as ray.init takes it); default: a fresh local "
                                  "Ray runtime of this command's own (never a cluster that "
                                  "RAY_ADDRESS or Ray's recorded-cluster file names).")]


OnceOpt = Annotated[bool, typer.Option("--once", help="Do at most one step, then exit (for "
                                                       "cron or a Kubernetes CronJob).")]
IntervalOpt = Annotated[float, typer.Option(help="Seconds between polls when not --once.")]
FedArg = Annotated[PathOrURL, typer.Argument(**LOCS, help="The federation: a folder (a "
                                                          "shared mount) or a URL prefix.")]
MetricsFileOpt = Annotated[PathOrURL | None, typer.Option(
    "--metrics-file", **LOC, help="After every step, write its state in Prometheus' text "
                                  "format here (for the node exporter's textfile "
                                  "collector).")]


def load_key(path: Path | None) -> Any:
    from ..formats.signing import load_signing_key

    return load_signing_key(path) if path is not None else None


def roster_from(path: Path | None) -> Any:
    from ..formats.signing import load_roster

    return load_roster(path) if path is not None else None


def warn(lines: list[str]) -> None:
    """Warnings go to stderr (and a log file), one line each, whatever the output format."""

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


def robust_rule(rule: str | None, clip_factor: float | None, trim_beta: float | None,
            krum_f: int | None, krum_m: int | None) -> RobustRule | None:
    """The robust rule the options name; a parameter of another rule is wrong use."""
    from ..strategies.robust import make_robust

    params = {"clip_factor": clip_factor, "trim_beta": trim_beta, "krum_f": krum_f,
              "krum_m": krum_m}
    if rule is None:
        given = [k for k, v in params.items() if v is not None]
        if given:
            raise UsageError(f"--{given[0].replace('_', '-')} needs --robust")
        return None
    return make_robust(rule, params)


def robust_json(rule: RobustRule | None) -> dict[str, object] | None:
    return None if rule is None else rule.to_json()


def storage_options(items: list[str]) -> dict[str, Any]:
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


def given_params(**params: float | None) -> dict[str, float | None]:
    """Only the parameters the user set, so a strategy can refuse those it does not take."""
    return {k: v for k, v in params.items() if v is not None}


def key_values(items: list[str]) -> dict[str, float | str]:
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


def topics(image_topic: str, mask_topic: str) -> Any:
    from ..vehicle_logs.reader import Topics

    return Topics(image_topic, mask_topic)


def decode_limits(max_pixels: int, max_chunk_bytes: int) -> Any:
    from ..vehicle_logs.limits import DecodeLimits

    if max_pixels < 1 or max_chunk_bytes < 1:
        raise UsageError("--max-pixels and --max-chunk-bytes must be positive")
    return DecodeLimits(max_chunk_bytes=max_chunk_bytes, max_pixels=max_pixels)


def utc_now() -> str:
    """The time a runner's log line starts with (UTC, seconds)."""
    import time

    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


MAX_ERROR_CHARS = 2000


def one_line(message: str, limit: int = MAX_ERROR_CHARS) -> str:
    """An error message as one line of at most about ``limit`` characters: a message that
    quotes a hostile file's field (50 MB of it, or a newline) must not flood a log."""
    text = message.replace("\r", "\\r").replace("\n", "\\n")
    if len(text) <= limit:
        return text
    keep = limit // 2
    return f"{text[:keep]} ... ({len(text) - 2 * keep} characters left out) ... {text[-keep:]}"


def interrupted(exc: BaseException) -> bool:
    """The exception was caused, at any depth, by a KeyboardInterrupt."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False
