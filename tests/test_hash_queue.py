"""``HashQueue``: updates of one key run in the order submitted, one at a time; ``bound``
returns only once every update but the newest ``keep`` is done, running updates itself
while the worker is behind, and none while it is not. Expectations are the orders and
threads the updates record themselves."""

from __future__ import annotations

import functools
import random
import threading
import time

import pytest

from fedrc_edge.cloud.hash_queue import HashQueue


def test_each_keys_updates_run_in_order_and_bound_keeps_at_most_keep_unfinished() -> None:
    rng = random.Random(7)
    plan = [(rng.randrange(5), rng.choice((0.0, 0.0005, 0.002)),
             rng.randrange(12) if rng.random() < 0.3 else None) for _ in range(300)]
    seen: dict[int, list[int]] = {k: [] for k in range(5)}
    running = dict.fromkeys(range(5), 0)
    overlap: list[int] = []
    done = [False] * len(plan)
    lock = threading.Lock()

    def update(key: int, seq: int, pause: float) -> None:
        with lock:
            running[key] += 1
            overlap.append(running[key])
        time.sleep(pause)
        with lock:
            running[key] -= 1
            seen[key].append(seq)
        done[seq] = True

    q = HashQueue()
    try:
        for seq, (key, pause, keep) in enumerate(plan):
            q.submit(key, functools.partial(update, key, seq, pause))
            if keep is not None:
                q.bound(keep)
                assert all(done[:max(seq + 1 - keep, 0)]), (seq, keep)
        q.bound(0)
        assert all(done)
    finally:
        q.close()
    assert seen == {k: [seq for seq, (key, _, _) in enumerate(plan) if key == k]
                    for k in range(5)}
    assert max(overlap) == 1  # never two updates of one key at once


def test_the_caller_hashes_while_the_worker_is_behind() -> None:
    """Forty updates of distinct keys, 2 ms each, then ``bound(0)``: the caller runs some of
    them instead of waiting, the worker the others."""
    ran: list[str] = []
    q = HashQueue()
    try:
        for key in range(40):
            q.submit(key, lambda: (time.sleep(0.002), ran.append(
                threading.current_thread().name)))
        q.bound(0)
    finally:
        q.close()
    assert len(ran) == 40
    assert "MainThread" in ran and "fedrc-merge-hashing" in ran


def test_the_caller_runs_nothing_while_the_worker_keeps_up() -> None:
    """``bound(keep)`` with at most ``keep`` updates unfinished returns at once: the update
    is the worker's."""
    ran: list[str] = []
    finished = threading.Event()
    q = HashQueue()
    try:
        q.submit(0, lambda: (ran.append(threading.current_thread().name), finished.set()))
        q.bound(1)
        assert finished.wait(10)
    finally:
        q.close()
    assert ran == ["fedrc-merge-hashing"]


def test_a_failed_update_is_raised_by_bound_and_close_stops_the_worker() -> None:
    def fail() -> None:
        raise OSError("disk gone")

    q = HashQueue()
    q.submit(0, fail)
    with pytest.raises(OSError, match="disk gone"):
        q.bound(0)
    q.close()
    assert not q._worker.is_alive()
