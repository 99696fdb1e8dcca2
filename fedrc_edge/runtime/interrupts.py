"""Ctrl-C and SIGTERM that are never lost, and the way an interrupted command ends.

Python runs a signal's handler in whatever frame is executing. When that frame is a weakref
callback or a ``__del__`` (importlib runs a module-lock callback at every import, and torch
imports lazily during its first steps), the exception the handler raises is printed as
"Exception ignored" and dropped, and a 100,000-step training run carries on as if no one
had pressed Ctrl-C. So both handlers here remember the signal as well as raising it, and
every progress tick (each training step, each frame read) and the pollers' loop raise it
again if it was dropped. The console script takes over Ctrl-C; in-process callers (a test,
a notebook) keep Python's own handler. SIGTERM is taken over only inside
``stop_on_sigterm`` (`cloud run`, `edge run`).

An interrupted command ends as Python ends on an uncaught Ctrl-C, and as a Ctrl-C'd Unix
program should: by SIGINT, after every exit handler has run (a shell reports status 130 and
a shell loop around it stops too). A plain exit 130 was not even what the process gave:
under ``python -m``, CPython remembers a KeyboardInterrupt that left a string ``exec``
(dataclasses and namedtuple build their methods that way) and kills itself with SIGINT at
exit whatever the exit code, which about one interrupted ingest in twenty hit.
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

_pressed = threading.Event()
_terminated = threading.Event()
_end_by_sigint = threading.Event()


class Stopped(BaseException):
    """SIGTERM arrived: unwind (a BaseException, so no handler of errors swallows it)."""


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    _pressed.set()
    raise KeyboardInterrupt


def record_interrupts() -> None:
    """From now on Ctrl-C (SIGINT) is remembered as well as raised. Only the main thread
    can set a handler; where SIGINT is ignored (a background job), it stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return
    signal.signal(signal.SIGINT, _on_sigint)
    atexit.register(_exit_hook)  # registered first, so it runs after every other


@contextmanager
def stop_on_sigterm() -> Iterator[threading.Event]:
    """While inside, SIGTERM raises ``Stopped`` in the main thread and is remembered; the
    event is set too, so a sleep can end at once."""

    def handler(signum: int, frame: FrameType | None) -> None:
        _terminated.set()
        raise Stopped(f"signal {signum}")

    if threading.current_thread() is not threading.main_thread():
        yield _terminated  # signals reach the main thread only
        return
    _terminated.clear()
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield _terminated
    finally:
        signal.signal(signal.SIGTERM, previous)
        _terminated.clear()


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if Ctrl-C was pressed, ``Stopped`` if SIGTERM came: the
    first raise was dropped, or some caller swallowed it."""
    if _pressed.is_set():
        raise KeyboardInterrupt
    if _terminated.is_set():
        raise Stopped(f"signal {signal.SIGTERM.value}")


def end_by_sigint() -> None:
    """The command was interrupted and has said so: once every exit handler has run (Ray's
    shutdown, say), the process ends by SIGINT."""
    _end_by_sigint.set()


def _exit_hook() -> None:
    if not _end_by_sigint.is_set():
        return
    sys.stdout.flush()
    sys.stderr.flush()
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGINT)
