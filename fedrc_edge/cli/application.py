"""The `fedrc` application: the commands in the order `fedrc --help` lists them, the root
options, `--config` files, and the mapping of errors to exit statuses (0 ok, 2 usage, 3 bad
or inconsistent input with one `error:` line, 1 otherwise). Imported by ``fedrc_edge.cli``
only once a command line needs it: `fedrc --version` does not.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from .. import __version__
from ..errors import FedrcError, UsageError
from ..files import backends
from . import checkpoints, cloud, edge, experiments, keys, logs, policy, watch
from .common import (
    LOCAL,
    interrupted,
    one_line,
    storage_options,
)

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

# the commands in the order `fedrc --help` lists them (typer keeps registration order)
COMMANDS: tuple[tuple[str, Callable[..., None]], ...] = (
    ("init", cloud.init), ("merge", cloud.merge), ("inspect", checkpoints.inspect),
    ("stats", logs.stats), ("ingest", edge.ingest), ("evaluate", checkpoints.evaluate),
    ("predict", checkpoints.predict), ("demo", experiments.demo), ("import", logs.import_),
    ("simulate", experiments.simulate), ("report", experiments.report),
    ("models", checkpoints.models), ("strategies", checkpoints.strategies),
    ("export", checkpoints.export), ("status", watch.status),
)
GROUPS = (("cloud", cloud.cloud_app), ("edge", edge.edge_app), ("keys", keys.keys_app))
cloud.cloud_app.command("policy")(policy.cloud_policy)
for _name, _command in COMMANDS:
    app.command(_name)(_command)
for _name, _group in GROUPS:
    app.add_typer(_group, name=_name)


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
    from ..runtime.progress import configure_logging

    if quiet and verbose:
        raise UsageError("--quiet and --verbose contradict each other")
    configure_logging(quiet, verbose, str(log_file) if log_file else None)
    if storage_option:
        backends.configure(storage_options(storage_option))


ROOT_OPTIONS_WITH_VALUE = ("--log-file", "--storage-option")
# the commands that take --config (`edge`: `edge run`), by the function whose options it sets
CONFIGURABLE: dict[str, Callable[..., None]] = {
    "init": cloud.init, "ingest": edge.ingest, "merge": cloud.merge, "stats": logs.stats,
    "evaluate": checkpoints.evaluate, "predict": checkpoints.predict,
    "simulate": experiments.simulate, "edge": edge.edge_run}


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
            from ..files.config_files import command_defaults

            defaults: dict[str, Any] = command_defaults(CONFIGURABLE[command], path)
            if command == "edge":  # `edge run`: the map nests under the group
                if not rest or rest[0] != "run":
                    raise UsageError("--config is taken by `fedrc edge run`")
                defaults = {"run": defaults}
            return argv[: i + 1] + rest[:j] + rest[j + drop:], {command: defaults}
    return argv, None


def dispatch(args: list[str]) -> int:
    """Run one command line: ``fedrc.cli.main`` without the environment's bookkeeping."""
    from ..runtime.interrupts import Stopped

    try:
        args, defaults = _config_defaults(args)
        # standalone: usage errors print and exit 2
        app(args=args, prog_name="fedrc", default_map=defaults)
    except SystemExit as exc:
        if interrupted(exc):  # typer turns Ctrl-C into a silent exit 130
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
        store = backends.backend_error(exc)
        if store is not None:  # credentials, endpoint, permissions: the user's to fix
            sys.stderr.write(f"error: {store}\n")
            return 3
        sys.stderr.write(f"error: internal error ({type(exc).__name__}: "
                         f"{one_line(str(exc))}); set FEDRC_DEBUG=1 for a traceback\n")
        return 1
    return 0
