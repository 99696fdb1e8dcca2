"""Runners that poll for days (`fedrc cloud run`, `fedrc edge run`): one step, then a sleep,
until the step says there is nothing more to wait for; SIGTERM stops them cleanly.

SIGTERM (what systemd, Kubernetes and cron's timeouts send) is turned into
``interrupts.Stopped`` in the main thread: a step in progress unwinds as from Ctrl-C, so
every staged write is aborted and nothing half-written is published; the next run resumes
from the files.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from .interrupts import raise_if_interrupted, stop_on_sigterm

T = TypeVar("T")


def poll(step: Callable[[], T], finished: Callable[[T], bool], once: bool, interval: float,
         say: Callable[[T], None]) -> T:
    """Run ``step`` (reporting each result with ``say``) until ``finished`` says so, or
    once; ``interval`` seconds between steps."""
    with stop_on_sigterm() as stopping:
        while True:
            result = step()
            say(result)
            raise_if_interrupted()  # a SIGTERM dropped where no progress tick raised it
            if once or finished(result):
                return result
            stopping.wait(interval)
