"""Progress and logging on stderr, readable on a terminal and in a log file alike.

On a terminal: a bar with the total, the rate and an ETA. Elsewhere (cron, systemd, CI, a
pipe): one plain line at most every 10 s (and at the end of each phase), with the count, the
total, the elapsed time and an ETA. `--quiet` silences both; `--verbose`, ``FEDRC_LOG=LEVEL``
and `--log-file FILE` choose what the ``fedrc`` logger writes where. Every tick is also where
a Ctrl-C or SIGTERM that Python dropped is raised again (``interrupts``).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Protocol

from .interrupts import raise_if_interrupted

LOG = logging.getLogger("fedrc")
LINE_EVERY_S = 10.0
_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


class ProgressSink(Protocol):
    """What library functions report progress to (the CLI passes a bar or a line writer)."""

    def phase(self, description: str, total: int | None, unit: str) -> None: ...

    def advance(self, n: int = 1, note: str | None = None) -> None: ...


def configure_logging(quiet: bool = False, verbose: bool = False,
                      log_file: str | None = None) -> None:
    """The ``fedrc`` logger: stderr at INFO (``--quiet``: WARNING, ``--verbose``: DEBUG,
    else ``FEDRC_LOG`` if set), and with a log file, everything at DEBUG with timestamps."""
    env = os.environ.get("FEDRC_LOG", "").upper()
    level = logging.WARNING if quiet else logging.DEBUG if verbose else (
        getattr(logging, env) if env in _LEVELS else logging.INFO)
    LOG.handlers.clear()
    LOG.propagate = False
    LOG.setLevel(logging.DEBUG)
    stderr = logging.StreamHandler(sys.stderr)
    stderr.setLevel(level)
    stderr.setFormatter(logging.Formatter("%(message)s"))
    LOG.addHandler(stderr)
    path = log_file or os.environ.get("FEDRC_LOG_FILE")
    if path:
        handler = logging.FileHandler(path)
        handler.setLevel(logging.DEBUG)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        LOG.addHandler(handler)


def _stderr_level() -> int:
    levels = [h.level for h in LOG.handlers if isinstance(h, logging.StreamHandler)
              and not isinstance(h, logging.FileHandler)]
    return min(levels) if levels else logging.INFO


def fmt_duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class LineProgress:
    """Plain lines through the logger: at most one every ``every`` seconds, and one when a
    phase that printed any ends (a command done within ``every`` prints none)."""

    def __init__(self, name: str, every: float | None = None) -> None:
        self.name = name
        self.every = LINE_EVERY_S if every is None else every
        self.printed = False
        self.printed_done = 0
        self.description = ""
        self.total: int | None = None
        self.unit = ""
        self.done = 0
        self.t0 = self.last = time.monotonic()
        self.note = ""

    def phase(self, description: str, total: int | None, unit: str) -> None:
        self._flush()
        self.description, self.total, self.unit, self.done = description, total, unit, 0
        self.t0 = self.last = time.monotonic()
        self.printed = False

    def advance(self, n: int = 1, note: str | None = None) -> None:
        raise_if_interrupted()
        self.done += n
        self.note = note or self.note
        now = time.monotonic()
        if now - self.last >= self.every:
            self.last = now
            self.printed = True
            self.printed_done = self.done
            LOG.info(self.line(now))

    def line(self, now: float) -> str:
        elapsed = now - self.t0
        text = f"{self.name}: {self.description} {self.done}"
        if self.total:
            pct = 100.0 * self.done / self.total
            text += f"/{self.total} {self.unit} ({pct:.0f}%), {fmt_duration(elapsed)} elapsed"
            if 0 < self.done < self.total:
                eta = elapsed * (self.total - self.done) / self.done
                text += f", ETA {fmt_duration(eta)}"
        else:
            text += f" {self.unit}, {fmt_duration(elapsed)} elapsed"
        return text + (f" ({self.note})" if self.note else "")

    def _flush(self) -> None:
        if self.printed and self.done != self.printed_done:  # the phase's final count
            LOG.info(self.line(time.monotonic()))
        self.printed = False

    def close(self) -> None:
        self._flush()


class BarProgress:
    """A rich bar per phase on a terminal: total, rate, elapsed, ETA, and a note."""

    def __init__(self, name: str) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.name = name
        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[unit]}"), TimeElapsedColumn(),
                            TextColumn("ETA"), TimeRemainingColumn(),
                            TextColumn("{task.fields[note]}"), console=Console(stderr=True),
                            transient=True)
        self.task: Any = None
        self.bar.start()

    def phase(self, description: str, total: int | None, unit: str) -> None:
        if self.task is not None:
            self.bar.remove_task(self.task)
        self.task = self.bar.add_task(f"{self.name}: {description}", total=total, unit=unit,
                                      note="")

    def advance(self, n: int = 1, note: str | None = None) -> None:
        raise_if_interrupted()
        if self.task is None:
            self.phase("", None, "")
        self.bar.update(self.task, advance=n, note=note or "")

    def close(self) -> None:
        self.bar.stop()


class _Silent:
    def phase(self, description: str, total: int | None, unit: str) -> None:
        pass

    def advance(self, n: int = 1, note: str | None = None) -> None:
        raise_if_interrupted()

    def close(self) -> None:
        pass


@contextmanager
def progress(name: str, enabled: bool = True) -> Iterator[ProgressSink]:
    """A bar on a terminal (unless ``enabled`` is False, as under ``--json``), plain lines
    elsewhere; under ``--quiet`` only a log file still gets the lines."""
    sink: BarProgress | LineProgress | _Silent
    to_file = any(isinstance(h, logging.FileHandler) for h in LOG.handlers)
    if _stderr_level() > logging.INFO:
        sink = LineProgress(name) if to_file else _Silent()
    elif enabled and sys.stderr.isatty():
        sink = BarProgress(name)
    else:
        sink = LineProgress(name)
    try:
        yield sink
    finally:
        sink.close()
