"""cli/README.md carries every command's --help as the CLI prints it; this keeps it current.
Set FEDRC_UPDATE_GOLDEN=1 to rewrite it."""

from __future__ import annotations

import io
import os
from contextlib import redirect_stdout
from pathlib import Path

import pytest

from fedrc_edge.cli import main

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ["init", "stats", "ingest", "merge", "evaluate", "inspect", "import", "simulate",
            "report", "demo", "models", "strategies", "keys new", "keys show", "predict",
            "export", "cloud start", "cloud run", "cloud policy", "edge run", "status"]
INTRO = """# `fedrc` command reference

All commands read files and write files; only `cloud run` and `edge run` stay running, as
pollers (each with `--once` for a scheduler). Every command that reports
takes `--json` (one JSON document on stdout; progress bars go to stderr). Outputs are written
atomically and never replace an existing file without `--force`.

Exit status: `0` ok, `2` wrong use (unknown option, contradicting flags), `3` bad or
inconsistent input (one line `error: ...`, no traceback), `130` interrupted (Ctrl-C: one
line `interrupted: ...`, then the process ends by SIGINT, as Ctrl-C'd programs do, so a shell
reports 130 and a shell loop stops; outputs are atomic, so nothing is left half-written), `143`
stopped by SIGTERM (`cloud run`, `edge run`: one line `stopped: ...`, nothing half-written
published), `1` anything else (set `FEDRC_DEBUG=1` for a traceback).

The golden scenarios in `scenarios/` are replayed by `tests/test_cli_scenarios.py`; their
expected outputs are in `golden/` (volatile fields such as times and hashes are masked).
"""


def _help(args: list[str]) -> str:
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main([*args, "--help"]) == 0
    return buf.getvalue().rstrip()


def render() -> str:
    parts = [INTRO, "## fedrc", "", "```text", _help([]), "```", ""]
    for cmd in COMMANDS:
        parts += [f"## fedrc {cmd}", "", "```text", _help(cmd.split()), "```", ""]
    return "\n".join(parts)


def test_reference_is_current(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    monkeypatch.setenv("TERMINAL_WIDTH", "100")
    path = ROOT / "cli" / "README.md"
    text = render()
    if os.environ.get("FEDRC_UPDATE_GOLDEN") == "1":
        path.write_text(text + "\n")
    assert path.read_text() == text + "\n", "run with FEDRC_UPDATE_GOLDEN=1 to refresh"
