"""Where per-item work runs: the one abstraction under both the statistics pass and the
vehicles' training (``executors.Executor`` extends it with ``train``). Low in the layers on
purpose: it imports nothing of the package, so a reader of logs can take a mapper without
reaching up to the trainers."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Protocol, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class Mapper(Protocol):
    """Runs ``fn`` over items, results in the items' order."""

    name: str

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
        """``fn`` over the items (a module-level function, for other processes)."""
        ...


class Serial:
    """Here, one item after another."""

    name = "local"

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
        return map(fn, items)


class Processes:
    """A pool of ``workers`` processes on this machine, for the length of one ``map``."""

    name = "processes"

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
        with ProcessPoolExecutor(max_workers=self.workers) as pool:
            yield from pool.map(fn, items)
