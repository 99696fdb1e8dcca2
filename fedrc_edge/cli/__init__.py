"""The `fedrc` command line: a thin layer over the library, one module per group of
commands (`cloud`, `edge`, `logs`, `checkpoints`, `experiments`, `keys`), `common` for what
they share and `application` for the typer application built from them.

This module is the entry point and stays light: `fedrc --version` is answered here without
importing typer or any command (issue 49: start-up is measured against `import torch`).

Exit status: 0 ok, 2 usage, 3 bad or inconsistent input (one `error:` line), 1 otherwise.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from .. import __version__


def main(argv: list[str] | None = None) -> int:
    """Entry point: maps errors to exit statuses and one-line messages."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args == ["--version"]:
        sys.stdout.write(f"fedrc {__version__}\n")
        return 0
    from ..files.backends import OPTIONS_ENV
    from ..formats.provenance import set_command
    from .application import dispatch

    set_command(args)
    saved_options = os.environ.get(OPTIONS_ENV)
    try:
        return dispatch(args)
    finally:
        # --storage-option hands its options to this command's workers through the
        # environment; a caller that runs several commands in one process (the tests, a
        # library user) must not inherit one command's endpoint in the next
        if saved_options is None:
            os.environ.pop(OPTIONS_ENV, None)
        else:
            os.environ[OPTIONS_ENV] = saved_options


INTERRUPTED = {
    "simulate": "interrupted: the rounds finished so far are kept; run the same command "
                "again to resume",
}


def run() -> None:
    """The console script: ``main``, with Ctrl-C as one line and an end by SIGINT (status 130
    in a shell; see ``interrupts``). (``main`` itself re-raises KeyboardInterrupt, so a
    caller's own Ctrl-C, pytest's say, is not swallowed.)"""
    from ..runtime.interrupts import end_by_sigint, record_interrupts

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


APPLICATION_NAMES = frozenset({"app", "dispatch", "COMMANDS", "GROUPS", "CONFIGURABLE",
                               "one_line"})


def __getattr__(name: str) -> Any:
    """``app``, ``COMMANDS``, ``one_line`` and the rest of ``APPLICATION_NAMES``, imported on
    first use (a submodule's name never reaches here once it is imported)."""
    if name not in APPLICATION_NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import import_module

    return getattr(import_module(f"{__name__}.application"), name)
