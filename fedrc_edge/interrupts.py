"""Ctrl-C that is never lost.

Python runs a signal's handler in whatever frame is executing. When that frame is a weakref
callback or a ``__del__`` (importlib runs a module-lock callback at every import, and torch
imports lazily during its first steps), the KeyboardInterrupt the handler raises is printed
as "Exception ignored" and dropped, and a 100,000-step training run carries on as if no one
had pressed Ctrl-C. The console script therefore records the interrupt as well as raising
it, and every progress tick (each training step, each frame read) raises it again if it was
dropped. In-process callers (a test, a notebook) keep Python's own handler.

An interrupted command ends as Python ends on an uncaught Ctrl-C, and as a Ctrl-C'd Unix
program should: by SIGINT, after every exit handler has run (a shell reports status 130 and
a shell loop around it stops too). Exiting with a plain 130 instead was not even reliable:
CPython remembers a KeyboardInterrupt that left any code run through ``PyRun_String`` (as
pybind11's ``exec`` inside torch does) and then kills itself with SIGINT at exit anyway, so
one run in twenty ended that way whatever we returned.
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
import threading
from types import FrameType

_pressed = threading.Event()
_end_by_sigint = threading.Event()


def _handler(signum: int, frame: FrameType | None) -> None:
    _pressed.set()
    raise KeyboardInterrupt


def record_interrupts() -> None:
    """From now on Ctrl-C (SIGINT) is remembered as well as raised. Only the main thread
    can set a handler; where SIGINT is ignored (a background job), it stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return
    signal.signal(signal.SIGINT, _handler)
    atexit.register(_exit_hook)  # registered first, so it runs after every other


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


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if Ctrl-C was pressed: its first raise was dropped, or some
    caller swallowed it."""
    if _pressed.is_set():
        raise KeyboardInterrupt
