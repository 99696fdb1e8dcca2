"""What `fedrc cloud run` and `fedrc edge run` do around each step: the status page and
the metrics file after it, and what a failing step leaves for an operator to see.

Nothing after a step blocks it: a status page or metrics file that cannot be written is
logged (one line, its kind) and tried again at the next step; the round's own files were
published before either. A step that fails (a store out past its client's retries, a full
disk) still writes the metrics file, with how many steps in a row have failed, since when
and the last error's kind and message (``fedrc_step_errors_total``,
``fedrc_step_failing_since_timestamp_seconds``, ``fedrc_last_step_error``), then fails as
before (one ``error:`` line, exit 3 for a bad input): the next run picks up from the files.
The count survives a ``--once`` run from cron, read back from the metrics file it wrote.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

from ..errors import FedrcError
from ..files import storage
from ..formats.step_error import StepError
from .metrics_file import Gauge, write_metrics

T = TypeVar("T")
Log = Callable[[str], None]
MAX_METRICS_BYTES = 1 << 20  # a metrics file read back for its failure count, at most


@dataclass(frozen=True)
class Failing:
    """Steps failed in a row, since when, and the last error."""

    count: int
    since: float
    last: StepError


def _previous(path: str | Path | None) -> Failing | None:
    """The failure count a previous run left in its metrics file (None: it succeeded)."""
    if path is None:
        return None
    try:
        data = storage.read_if_present(storage.location(path), MAX_METRICS_BYTES)
    except (FedrcError, OSError):  # an unreadable file is no count, never a failure
        return None
    if data is None:
        return None
    text = data.decode("utf-8", "replace")
    count = re.search(r"^fedrc_step_errors_total(?:\{[^}]*\})? ([0-9.e+]+)$", text, re.M)
    since = re.search(r"^fedrc_step_failing_since_timestamp_seconds(?:\{[^}]*\})? "
                      r"([0-9.e+]+)$", text, re.M)
    if count is None or since is None or float(count.group(1)) < 1:
        return None
    return Failing(int(float(count.group(1))), float(since.group(1)),
                   StepError("bug", "(previous run)"))


def failure_gauges(base: dict[str, str], failing: Failing | None) -> list[Gauge]:
    """The failing step's gauges (zero and absent when the last step succeeded)."""
    if failing is None:
        return [Gauge("fedrc_step_errors_total", "Steps that failed in a row, up to the "
                      "last one (0: the last step succeeded).", [(base, 0.0)])]
    return [Gauge("fedrc_step_errors_total", "Steps that failed in a row, up to the last "
                  "one (0: the last step succeeded).", [(base, float(failing.count))]),
            Gauge("fedrc_step_failing_since_timestamp_seconds", "When the first of the "
                  "failing steps in a row failed.", [(base, failing.since)]),
            Gauge("fedrc_last_step_error", "The last failed step's error (its kind and "
                  "message as labels).", [({**base, "kind": failing.last.kind,
                                            "message": failing.last.message[:200]}, 1.0)])]


class RunnerLoop(Generic[T]):
    """One runner's steps with what follows each: ``after(action, started, ended)`` (the
    status page, say) and ``gauges(action, started, ended)`` for the metrics file."""

    def __init__(self, base: dict[str, str], metrics_file: str | Path | None, log: Log,
                 gauges: Callable[[T, float, float], Sequence[Gauge]],
                 after: Callable[[T, float], None] | None = None,
                 on_failure: Callable[[Failing], None] | None = None) -> None:
        """``on_failure``: told of each failing step (the status page's banner)."""
        self.base = base
        self.metrics_file = metrics_file
        self.log = log
        self.gauges = gauges
        self.after = after
        self.on_failure = on_failure
        self.failing = _previous(metrics_file)

    def _write(self, gauges: Callable[[], Sequence[Gauge]]) -> None:
        """The metrics file, with the failure gauges; gathering the gauges (they read the
        store) or writing the file failing never fails the step."""
        if self.metrics_file is None:
            return
        try:
            write_metrics(self.metrics_file, [*gauges(), *failure_gauges(self.base,
                                                                      self.failing)])
        except Exception as exc:  # noqa: BLE001 - never fails the step; tried next step
            err = StepError.of(exc)
            self.log(f"metrics file {self.metrics_file} not written ({err.kind}): "
                     f"{err.message}; tried again at the next step")

    def run(self, step: Callable[[], T]) -> T:
        """The step, then what follows it; a failing step is counted and re-raised."""
        started = time.time()
        try:
            action = step()
        except Exception as exc:
            err = StepError.of(exc)
            prev = self.failing
            self.failing = Failing((prev.count if prev else 0) + 1,
                                   prev.since if prev else started, err)
            self._write(lambda: [])
            if self.on_failure is not None:
                try:
                    self.on_failure(self.failing)
                except Exception as again:  # noqa: BLE001 - the step's error is reported
                    self.log(f"status page not written ({StepError.of(again).kind})")
            raise
        ended = time.time()
        self.failing = None
        if self.after is not None:
            try:
                self.after(action, ended)
            except Exception as exc:  # noqa: BLE001 - the round is published already
                err = StepError.of(exc)
                self.log(f"status page not written ({err.kind}): {err.message}; tried "
                         "again at the next step")
        self._write(lambda: self.gauges(action, started, ended))
        return action
