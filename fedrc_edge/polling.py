"""Runners that poll for days (`fedrc cloud run`, `fedrc edge run`): one step, then a sleep,
until the step says there is nothing more to wait for; SIGTERM stops them cleanly.

SIGTERM (what systemd, Kubernetes and cron's timeouts send) is turned into ``Stopped`` in the
main thread: a step in progress unwinds as from Ctrl-C, so every staged write is aborted
and nothing half-written is published; the next run resumes from the files.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import TypeVar

T = TypeVar("T")


class Stopped(BaseException):
    """SIGTERM arrived: unwind (a BaseException, so no handler of errors swallows it)."""


@contextmanager
def stop_on_sigterm() -> Iterator[threading.Event]:
    """While inside, SIGTERM raises ``Stopped`` in the main thread; the event is set too,
    so a sleep can end at once."""
    stopping = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stopping.set()
        raise Stopped(f"signal {signum}")

    if threading.current_thread() is not threading.main_thread():
        yield stopping  # signals reach the main thread only
        return
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield stopping
    finally:
        signal.signal(signal.SIGTERM, previous)


def poll(step: Callable[[], T], finished: Callable[[T], bool], once: bool, interval: float,
         say: Callable[[T], None]) -> T:
    """Run ``step`` (reporting each result with ``say``) until ``finished`` says so, or
    once; ``interval`` seconds between steps."""
    with stop_on_sigterm() as stopping:
        while True:
            result = step()
            say(result)
            if once or finished(result):
                return result
            stopping.wait(interval)
