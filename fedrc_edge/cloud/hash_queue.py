"""The merge's hash updates, kept in order for each input, run by a worker thread and, when
the worker falls behind, by the thread that reads the pieces (``streaming.Hashing``).

Why not a ``ThreadPoolExecutor``: a pool's caller can only wait for a queued task, never run
it. At 8 edges hashing is the merge's longest chain: one hashing thread was busy 0.85–0.96 s
of a 1.04–1.23 s merge while the reading thread's own work took 0.56–0.62 s, the rest spent
waiting (docs/benchmarks.md, the sixth round). Here the reading thread, instead of waiting,
takes the oldest update it may run (none of its input's earlier updates still running) and
hashes it itself, so both cores hash whenever the worker is behind, and the reading thread
leaves the worker alone when it is not (a merge bound by its aggregation, a robust rule's,
is unchanged).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(eq=False)
class _Update:
    key: int  # the input whose hash it updates
    run: Callable[[], None]
    done: bool = False


class HashQueue:
    """Updates submitted in turn run in that order for each key (an input's hash sees its
    bytes in file order); updates of different keys may run at once on two threads."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._waiting: deque[_Update] = deque()  # submitted, not started, in order
        # submitted, oldest first; done ones leave once every older one is done
        self._unfinished: deque[_Update] = deque()
        self._running: set[int] = set()  # keys with an update running
        self._error: BaseException | None = None
        self._closed = False
        self._worker = threading.Thread(target=self._work, name="fedrc-merge-hashing",
                                        daemon=True)
        self._worker.start()

    def submit(self, key: int, run: Callable[[], None]) -> None:
        """Run ``run`` after every update of ``key`` submitted before it."""
        update = _Update(key, run)
        with self._cond:
            self._waiting.append(update)
            self._unfinished.append(update)
            self._cond.notify_all()

    def bound(self, keep: int) -> None:
        """Return once every update but the ``keep`` newest is done; until then this thread
        runs the oldest update it may, or waits for the worker's. A failed update's error
        is raised here."""
        while True:
            with self._cond:
                if self._error is not None:
                    raise self._error
                if len(self._unfinished) <= keep:
                    return
                update = self._take()
                if update is None:
                    self._cond.wait()
                    continue
            self._run(update)

    def close(self) -> None:
        """Stop the worker (updates not yet started are dropped)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._worker.join()

    def _take(self) -> _Update | None:
        """The oldest waiting update whose key has none running (the first of its key in
        the queue: its earlier ones have all started), marked running. Under the lock."""
        for at, update in enumerate(self._waiting):
            if update.key not in self._running:
                del self._waiting[at]
                self._running.add(update.key)
                return update
        return None

    def _run(self, update: _Update) -> None:
        error = None
        try:
            update.run()
        except BaseException as exc:  # raised by the next bound()
            error = exc
        with self._cond:
            update.done = True
            self._running.discard(update.key)
            if error is not None and self._error is None:
                self._error = error
            while self._unfinished and self._unfinished[0].done:
                self._unfinished.popleft()
            self._cond.notify_all()

    def _work(self) -> None:
        while True:
            with self._cond:
                update = None
                while not self._closed:
                    update = self._take()
                    if update is not None:
                        break
                    self._cond.wait()
                if update is None:
                    return
            self._run(update)
