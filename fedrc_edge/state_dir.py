"""Strategy state that survives between rounds, in ``ingest --state-dir DIR``, committed
together with the edge checkpoint (formats/strategies.md, "State folders").

Layout::

    DIR/LOCK                     flock'd by the one ingest using the folder
    DIR/CURRENT                  JSON pointer to the newest state, replaced atomically
    DIR/rounds/R-SHA/            one folder per round: vehicle-ID.safetensors (FedDyn g_k,
                                 SCAFFOLD c_k), edge-ID.safetensors (FedAvgM v, FedDyn h)

A round commits in this order: the checkpoint is written to its temp file (so its sha256 is
known), the new state folder is written, ``CURRENT`` is switched to it (recording the
checkpoint's path and sha256 and the previous folder), and only then is the checkpoint
published. A round is complete exactly when its checkpoint exists with the recorded sha256
(or the next base lists that sha256 among its edges, for a checkpoint moved away after the
merge); otherwise the next ingest reads the previous folder. A kill at any point therefore
leaves either the old round or the new one, never half of each. IDs are percent-encoded,
so distinct ids never share a file, and each file records the id it holds.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import torch

from . import bounded_json
from .atomic import sha256_file, write_bytes
from .errors import FedrcError
from .safetensors_io import SafetensorsFile, write_file

META = "fedrc-state"
POINTER = "CURRENT"
LOCK = "LOCK"
ROUNDS = "rounds"
_MAX_NAME = 200


def encode_id(ident: str) -> str:
    """An injective, filesystem-safe name for an id: percent-encoding (``%`` itself
    escaped), or for very long ids ``%~`` and their sha256 (percent-encoding never writes
    ``%~``)."""
    enc = urllib.parse.quote(ident, safe="")
    if enc in (".", "..") or len(enc) > _MAX_NAME:
        return "%~" + hashlib.sha256(ident.encode("utf-8", "surrogatepass")).hexdigest()
    return enc


def state_file_name(kind: str, ident: str) -> str:
    return f"{kind}-{encode_id(ident)}.safetensors"


@dataclass(frozen=True)
class Pointer:
    """What ``CURRENT`` says: the newest state folder and the round that wrote it."""

    round: int
    folder: str
    base_sha256: str
    checkpoint_path: str
    checkpoint_sha256: str
    previous: str | None

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


class StateDir:
    """One ingest's hold on a state folder: lock, pick the state to read, commit the next.

    Use as a context manager; a second ingest on the same folder is refused while the first
    holds the lock."""

    def __init__(self, root: str | Path, model: str, strategy: str) -> None:
        self.root = Path(root)
        self.model = model
        self.strategy = strategy
        self.folder: Path | None = None  # the state to read; None: first round
        self._lock_fd: int | None = None
        self._pointer: Pointer | None = None

    def __enter__(self) -> StateDir:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise FedrcError(f"{self.root}: cannot use as a state folder: {exc.strerror}"
                             ) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            os.close(fd)
            raise FedrcError(f"{self.root}: another ingest is using this state folder; wait "
                             "for it to finish (one ingest per state folder at a time)") from exc
        self._lock_fd = fd
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing releases the flock
            self._lock_fd = None

    def _read_pointer(self) -> Pointer | None:
        p = self.root / POINTER
        if not p.is_file():
            return None
        try:
            doc = bounded_json.loads(p.read_bytes()[: 1 << 16])
            return Pointer(int(doc["round"]), str(doc["folder"]), str(doc["base_sha256"]),
                           str(doc["checkpoint_path"]), str(doc["checkpoint_sha256"]),
                           None if doc["previous"] is None else str(doc["previous"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise FedrcError(f"{p}: state pointer is damaged ({exc})") from exc

    def resolve(self, base_sha: str, base_header: dict[str, Any]) -> None:
        """Choose the state this round reads: the newest complete round's. Refuses a base
        this folder already advanced from (a round must not be ingested twice)."""
        ptr = self._read_pointer()
        self._pointer = ptr
        if ptr is None:
            legacy = any(self.root.glob("*-*.safetensors"))
            self.folder = self.root if legacy else None  # 0.1's flat layout is still read
            self._sweep(keep=set())
            return
        if _completed(ptr, base_header):
            if ptr.base_sha256 == base_sha:
                raise FedrcError(f"{self.root}: state was already advanced from this base "
                                 f"(round {ptr.round}, {ptr.checkpoint_path}); a round must "
                                 "not be ingested twice into one state folder")
            self.folder = self.root / ptr.folder
        else:  # that round never published its checkpoint: it is redone from the one before
            self.folder = self.root / ptr.previous if ptr.previous else None
        self._sweep(keep={p for p in (ptr.folder, ptr.previous) if p})

    def load(self, kind: str, ident: str, shapes: dict[str, tuple[int, ...]]
             ) -> dict[str, torch.Tensor]:
        """A vehicle's or edge's state; empty when it is seen for the first time."""
        if self.folder is None:
            return {}
        p = self.folder / state_file_name(kind, ident)
        if not p.is_file():
            return {}
        with SafetensorsFile(p) as f:
            try:
                info: dict[str, Any] = bounded_json.loads(f.metadata.get(META, "{}"))
            except ValueError as exc:
                raise FedrcError(f"{p}: state file has a damaged header") from exc
            if info.get("model") != self.model or info.get("strategy") != self.strategy:
                raise FedrcError(f"{p}: state of model {info.get('model')!r} / strategy "
                                 f"{info.get('strategy')!r}, not {self.model!r} / "
                                 f"{self.strategy!r}")
            if info.get("kind") != kind or info.get("id") != ident:
                raise FedrcError(f"{p}: holds the state of {info.get('kind')} "
                                 f"{info.get('id')!r}, not {kind} {ident!r}")
            tensors = dict(f.iter_tensors())
        for name, t in tensors.items():
            key = name.split(".", 1)[1] if "." in name else name
            if key not in shapes or tuple(t.shape) != shapes[key]:
                raise FedrcError(f"{p}: tensor {name!r} does not fit model {self.model!r}")
        return tensors

    def commit(self, round_: int, base_sha: str, checkpoint: Path, checkpoint_sha: str,
               states: dict[tuple[str, str], dict[str, torch.Tensor]]) -> None:
        """Write the new state folder (the new states, plus every state this round did not
        touch, carried over by hard link) and switch ``CURRENT`` to it. The caller publishes
        the checkpoint afterwards; until then the round counts as not done."""
        name = f"{ROUNDS}/{round_:06d}-{checkpoint_sha[:16]}"
        new = self.root / name
        if new.exists():
            shutil.rmtree(new)
        new.mkdir(parents=True)
        for (kind, ident), tensors in states.items():
            meta = {"model": self.model, "strategy": self.strategy, "base_sha256": base_sha,
                    "round": round_, "kind": kind, "id": ident}
            write_file(new / state_file_name(kind, ident), tensors, {META: json.dumps(meta)},
                       force=False, digest=False)  # nothing records a state file's sha256
        if self.folder is not None:
            for old in sorted(self.folder.glob("*-*.safetensors")):
                if not (new / old.name).exists():
                    os.link(old, new / old.name)
        _fsync_dir(new)
        previous = None
        if self.folder is not None:
            previous = str(self.folder.relative_to(self.root)) if self.folder != self.root \
                else "."
        ptr = Pointer(round_, name, base_sha, str(Path(checkpoint).resolve()), checkpoint_sha,
                      previous)
        write_bytes(self.root / POINTER, json.dumps(ptr.to_json(), indent=1).encode(),
                    force=True)
        self._pointer = ptr

    def _sweep(self, keep: set[str]) -> None:
        """Remove round folders that no pointer can reach (left by killed rounds)."""
        rounds = self.root / ROUNDS
        if not rounds.is_dir():
            return
        for d in rounds.iterdir():
            if f"{ROUNDS}/{d.name}" not in keep and d.is_dir():
                shutil.rmtree(d, ignore_errors=True)

    def tidy(self) -> None:
        """After the checkpoint is published: keep the newest and the previous folder."""
        ptr = self._pointer
        if ptr is not None:
            self._sweep(keep={p for p in (ptr.folder, ptr.previous) if p})


def _completed(ptr: Pointer, base_header: dict[str, Any]) -> bool:
    """The pointer's round published its checkpoint: it exists with the recorded sha256, or
    the base being ingested was merged from it."""
    if any(c.get("sha256") == ptr.checkpoint_sha256 for c in base_header.get("children", [])):
        return True
    p = Path(ptr.checkpoint_path)
    return p.is_file() and sha256_file(p) == ptr.checkpoint_sha256


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
