"""An experiment's tables on disk: ``metrics.csv`` (a row per run, round, definition and
test group) and ``confusion.json`` (each run's newest confusion matrix), read into and
written from their records (`records.MetricsRow`, `records.Confusion`). Shards of one
experiment share them: each update re-reads and rewrites them under `table_lock`."""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
from collections.abc import Iterator
from pathlib import Path

from ..files.atomic import write_bytes
from .records import COLUMNS, Confusion, MetricsRow


def read_metrics(path: Path) -> list[MetricsRow]:
    """``metrics.csv``'s rows (none if there is no table yet)."""
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        return [MetricsRow.from_csv(cells) for cells in csv.DictReader(fh)]


def write_metrics(path: Path, rows: list[MetricsRow]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r.to_csv())
    write_bytes(path, buf.getvalue().encode(), force=True)


def read_confusions(path: Path) -> dict[str, Confusion]:
    """``confusion.json``: run -> its newest round's confusion matrix."""
    if not path.is_file():
        return {}
    return {run: Confusion.from_json(c) for run, c in json.loads(path.read_text()).items()}


def write_confusions(path: Path, runs: dict[str, Confusion]) -> None:
    write_bytes(path, json.dumps({run: c.to_json() for run, c in runs.items()}).encode(),
                force=True)


@contextlib.contextmanager
def table_lock(out: Path) -> Iterator[None]:
    """Held while a process re-reads and rewrites the tables of the folder ``out``."""
    with open(out / ".tables.lock", "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
