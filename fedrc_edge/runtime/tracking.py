"""Experiment tracking in TensorBoard event files (`--tensorboard DIR`, the `tensorboard`
extra): what a Flower or Lightning user reads in the tool they already use. One run folder
per edge round (a vehicle's loss at every optimizer step, its learning rate and samples a
second), one for the cloud (each edge's weight, distance and update norm by round), one per
simulated run (every metric by round, each edge's weight). Written with PyTorch's own
`SummaryWriter`; read back in the tests with TensorBoard's `EventAccumulator`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import UsageError
from ..formats.header import Header


def require_tensorboard() -> None:
    """Refuse ``--tensorboard`` before any work when its extra is not installed."""
    try:
        import tensorboard  # noqa: F401  (torch's SummaryWriter needs the package)
    except ImportError as exc:
        raise UsageError("--tensorboard needs the tensorboard extra: pip install "
                         "'fedrc-edge[tensorboard]' (in a clone of this repository: "
                         ".venv/bin/pip install '.[tensorboard]')") from exc


class EventLog:
    """One TensorBoard run folder; ``scalar`` adds a point, ``close`` flushes the file."""

    def __init__(self, folder: str | Path) -> None:
        require_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._writer: Any = SummaryWriter(str(self.folder))

    def scalar(self, tag: str, value: float, step: int) -> None:
        self._writer.add_scalar(tag, float(value), int(step))

    def close(self) -> None:
        self._writer.flush()
        self._writer.close()

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_folder(root: str | Path, *parts: str) -> Path:
    """A run folder under ``root`` whose name cannot climb out of it (ids are user text)."""
    safe = [p.replace("/", "%2F").replace("\\", "%5C") or "_" for p in parts]
    safe = ["%2E%2E" if p == ".." else ("%2E" if p == "." else p) for p in safe]
    return Path(root).joinpath(*safe)


def log_merge(events: EventLog, header: Header) -> None:
    """The cloud's round: every edge's weight, uncapped weight, Bhattacharyya distance, size
    share and (when screened) update norm and ratio, at step = the global's round."""
    rnd = header.round
    for c in header.children:
        events.scalar(f"weight/{c.id}", c.weight, rnd)
        events.scalar(f"distance/{c.id}", c.distance, rnd)
        events.scalar(f"proportion/{c.id}", c.proportion, rnd)
    screen = header.screening
    if screen is None:
        return
    for ident, norm in (screen.update_norms or {}).items():
        events.scalar(f"update_norm/{ident}", norm, rnd)
    for ident, ratio in screen.ratios().items():
        events.scalar(f"update_ratio/{ident}", ratio, rnd)
