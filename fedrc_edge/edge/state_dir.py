"""Strategy state that survives between rounds, in ``ingest --state-dir DIR``, committed
together with the edge checkpoint (formats/strategies.md, "State folders").

Layout::

    DIR/LOCK                     flock'd by the one ingest using the folder (in an object
                                 store: created with If-None-Match by it, deleted at its end)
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

import errno
import fcntl
import json
import os
import re
import shutil
import socket
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import torch

from ..errors import FedrcError
from ..files import bounded_json, storage
from ..files.storage import Location, encode_id, location
from ..formats.header import Header
from ..formats.provenance import created_at
from ..formats.safetensors_io import MAX_HEADER_BYTES, SafetensorsFile, write_file

META = "fedrc-state"
POINTER = "CURRENT"
LOCK = "LOCK"
ROUNDS = "rounds"
REPAIR = ("restore it from a backup, or move the whole state folder aside to start this "
          "edge's state afresh")


def state_file_name(kind: str, ident: str) -> str:
    return f"{kind}-{encode_id(ident)}.safetensors"


ROUND_NAME = re.compile(r"[0-9]{6}-[0-9a-f]{16}")  # RRRRRR-SHA16: a round folder we wrote
# a state file, or the temp file of one whose writer was killed (atomic.AtomicFile's names)
STATE_NAME = re.compile(r"(vehicle|edge|carry)-[^/]+\.safetensors|\.(vehicle|edge|carry)-[^/]+"
                        r"\.safetensors\.[A-Za-z0-9_]+\.tmp")
SHA256 = re.compile(r"[0-9a-f]{64}")
MAX_POINTER = 1 << 16


@dataclass(frozen=True)
class Pointer:
    """What ``CURRENT`` says: the newest state folder, the round that wrote it, and the
    checkpoint it was committed with (its size, so that only a file of that size is ever
    hashed to tell whether the round was published)."""

    round: int
    folder: str
    base_sha256: str
    checkpoint_path: str
    checkpoint_sha256: str
    checkpoint_bytes: int | None  # None: written before the size was recorded
    previous: str | None

    def to_json(self) -> dict[str, object]:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, doc: Any) -> Pointer:
        """A pointer whose every field is what this tool writes: round folders inside
        ``rounds/`` by their exact names (never a path out of the state folder)."""
        if not isinstance(doc, dict):
            raise ValueError("not a JSON object")
        rnd, bytes_ = doc["round"], doc.get("checkpoint_bytes")
        for key, value in (("round", rnd), ("checkpoint_bytes", bytes_)):
            if value is None and key == "checkpoint_bytes":
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{key} {value!r} is not a count")
        for key in ("folder", "previous"):
            value = doc[key]
            if value is None and key == "previous":
                continue
            if not isinstance(value, str) or not _own_folder(value):
                raise ValueError(f"{key} {str(value)[:80]!r} is not a round folder of this "
                                 f"state folder ({ROUNDS}/RRRRRR-SHA16)")
        for key in ("base_sha256", "checkpoint_sha256"):
            if not isinstance(doc[key], str) or not SHA256.fullmatch(doc[key]):
                raise ValueError(f"{key} is not a sha256")
        path = doc["checkpoint_path"]
        if not isinstance(path, str) or not 0 < len(path) <= 4096:
            raise ValueError("checkpoint_path is not a location")
        return cls(rnd, doc["folder"], doc["base_sha256"], path, doc["checkpoint_sha256"],
                   bytes_, doc["previous"])


def _own_folder(name: str) -> bool:
    head, sep, tail = name.partition("/")
    return name == "." or (head == ROUNDS and sep == "/" and ROUND_NAME.fullmatch(tail)
                           is not None)


class StateDir:
    """One ingest's hold on a state folder: lock, pick the state to read, commit the next.

    Use as a context manager; a second ingest on the same folder is refused while the first
    holds the lock."""

    def __init__(self, root: str | Path, model: str, strategy: str) -> None:
        self.root = location(root)
        self.model = model
        self.strategy = strategy
        self.folder: Location | None = None  # the state to read; None: first round
        self._folder_name: str | None = None  # the same, relative to the root
        self._lock_fd: int | None = None
        self._lock_url: str | None = None
        self._pointer: Pointer | None = None
        self._created: list[Path] = []  # folders this hold made, innermost first

    def __enter__(self) -> StateDir:
        root = storage.local_path(self.root)
        if root is None:
            return self._lock_remote(str(self.root))
        missing = [d for d in (root, *root.parents) if not d.exists()]
        try:
            root.mkdir(parents=True, exist_ok=True)
            self._created = missing  # removed again if this ingest is refused
            # never through a link: a dangling LOCK link would create its target elsewhere
            fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            self._remove_created()
            why = "it is a link" if exc.errno == errno.ELOOP else exc.strerror
            raise FedrcError(f"{root / LOCK}: cannot lock the state folder ({why})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            os.close(fd)
            raise FedrcError(f"{self.root}: another ingest is using this state folder; wait "
                             "for it to finish (one ingest per state folder at a time)") from exc
        self._lock_fd = fd
        return self

    def _lock_remote(self, root: str) -> StateDir:
        """An object store has no flock: the lock is an object created only if absent."""
        url = str(storage.join(root, LOCK))
        holder = json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                             "since": created_at()}).encode()
        if not storage.create_exclusive(url, holder):
            raise FedrcError(f"{root}: another ingest is using this state folder ({url} "
                             "exists); wait for it to finish, or delete that object if the "
                             "ingest holding it died")
        self._lock_url = url
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._lock_url is not None:
            storage.remove(self._lock_url)
            self._lock_url = None
        if self._lock_fd is not None:
            if exc is not None and self._created:  # refused: leave no folder behind
                (self.root / LOCK).unlink(missing_ok=True)  # type: ignore[operator]
            os.close(self._lock_fd)  # closing releases the flock
            self._lock_fd = None
        if exc is not None:
            self._remove_created()

    def _remove_created(self) -> None:
        """The folders this ingest created, when they are still empty."""
        for d in self._created:
            try:
                d.rmdir()
            except OSError:
                break
        self._created = []

    def _read_pointer(self) -> Pointer | None:
        """``CURRENT``, or None in a folder with no rounds yet. A missing pointer beside
        rounds, or one that is no regular file or says anything this tool would not
        write, is refused with the repair: the state is never guessed (nor deleted)."""
        p = storage.join(self.root, POINTER)
        self._rounds_folder()  # before any state is read through it
        local = storage.local_path(p)
        if local is not None and (local.is_symlink() or (local.exists() and not local.is_file())):
            raise FedrcError(f"{p}: state pointer is not a regular file; {REPAIR}")
        if not storage.is_file(p):
            rounds = self._round_names()  # listed only when there is no pointer
            if rounds:
                raise FedrcError(f"{p}: missing, but {storage.join(self.root, ROUNDS)} holds "
                                 f"{len(rounds)} round(s); {REPAIR}")
            return None
        try:
            return Pointer.from_json(bounded_json.loads(storage.read_bytes(p, MAX_POINTER)))
        except (FedrcError, ValueError, KeyError) as exc:
            raise FedrcError(f"{p}: state pointer is damaged ({exc}); {REPAIR}") from exc

    def _rounds_folder(self) -> Location:
        """``rounds/``, refused when it is a link or a file: nothing outside the state folder
        is ever read or deleted through it."""
        rounds = storage.join(self.root, ROUNDS)
        local = storage.local_path(rounds)
        if local is not None and (local.is_symlink() or (local.exists() and not local.is_dir())):
            raise FedrcError(f"{rounds}: is not a folder of this state folder (a link or a "
                             "file); a state folder never follows links out of itself")
        return rounds

    def _round_names(self) -> list[str]:
        """The entries of ``rounds/``."""
        rounds = self._rounds_folder()
        local = storage.local_path(rounds)
        if local is not None:
            return sorted(e.name for e in os.scandir(local)) if local.exists() else []
        return [storage.name(d) for d in storage.subfolders(rounds)] \
            if storage.is_dir(rounds) else []

    def resolve(self, base_sha: str, base_header: Header,
                base_bytes: int | None = None) -> None:
        """Choose the state this round reads: the newest complete round's. Refuses a base
        this folder already advanced from (a round must not be ingested twice), or one
        older than its state. ``base_bytes`` (the base file's size) bounds what a pointer
        written before checkpoint sizes were recorded may make this hash."""
        ptr = self._read_pointer()
        self._pointer = ptr
        if ptr is None:  # 0.1's flat layout (local folders only) is still read
            root = storage.local_path(self.root)
            legacy = root is not None and any(root.glob("*-*.safetensors"))
            self._use("." if legacy else None)
            self._sweep(keep=set())
            return
        new_round = base_header.round + 1
        if _completed(ptr, base_header, base_bytes):
            if ptr.base_sha256 == base_sha:
                raise FedrcError(f"{self.root}: state was already advanced from this base "
                                 f"(round {ptr.round}, {ptr.checkpoint_path}); a round must "
                                 "not be ingested twice into one state folder")
            self._refuse_older(ptr.round, new_round)
            self._use(ptr.folder)
        else:  # that round never published its checkpoint: it is redone from the one before
            self._refuse_older(ptr.round - 1, new_round)
            self._use(ptr.previous or None)
        self._sweep(keep={p for p in (ptr.folder, ptr.previous) if p})

    def _refuse_older(self, state_round: int, new_round: int) -> None:
        """A state folder only moves forward: a base older than its newest complete round
        would restart SCAFFOLD's or FedDyn's state from an older one."""
        if new_round <= state_round:
            raise FedrcError(f"{self.root}: its state is at round {state_round}, but the base "
                             f"is round {new_round - 1} (this ingest would write round "
                             f"{new_round}); ingest from the newest global, or give a new "
                             "--state-dir to start a separate line of state")

    def _use(self, name: str | None) -> None:
        self._folder_name = name
        self.folder = None if name is None else (
            self.root if name == "." else storage.join(self.root, *name.split("/")))

    def load(self, kind: str, ident: str, shapes: dict[str, tuple[int, ...]]
             ) -> dict[str, torch.Tensor]:
        """A vehicle's or edge's state; empty when it is seen for the first time."""
        if self.folder is None:
            return {}
        p = storage.join(self.folder, state_file_name(kind, ident))
        if not storage.is_file(p):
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

    def commit(self, round_: int, base_sha: str, checkpoint: Location, checkpoint_sha: str,
               checkpoint_bytes: int, states: dict[tuple[str, str], dict[str, torch.Tensor]]
               ) -> None:
        """Write the new state folder (the new states, plus every state this round did not
        touch, carried over by hard link) and switch ``CURRENT`` to it. The caller publishes
        the checkpoint afterwards; until then the round counts as not done."""
        name = f"{ROUNDS}/{round_:06d}-{checkpoint_sha[:16]}"
        new = storage.join(self.root, ROUNDS, name.split("/")[1])
        if storage.exists(new):  # a killed try of this very round
            if not _only_state_files(new):
                raise FedrcError(f"{new}: holds files this tool did not write; move them "
                                 "out of the state folder")
            _remove_tree(new)
        local = storage.local_path(new)
        if local is not None:
            local.mkdir(parents=True)
        try:
            self._write_round(new, name, round_, base_sha, checkpoint, checkpoint_sha,
                              checkpoint_bytes, states)
        except BaseException:
            # no pointer names the new folder yet: remove what it holds (a full disk, a
            # failed write), so that the next run finds the state as it was before
            if storage.exists(new) and _only_state_files(new):
                _remove_tree(new)
            raise

    def _write_round(self, new: Location, name: str, round_: int, base_sha: str,
                     checkpoint: Location, checkpoint_sha: str, checkpoint_bytes: int,
                     states: dict[tuple[str, str], dict[str, torch.Tensor]]) -> None:
        """The new state folder's files, then ``CURRENT`` switched to it."""
        local = storage.local_path(new)
        written = set()
        for (kind, ident), tensors in states.items():
            meta = {"model": self.model, "strategy": self.strategy, "base_sha256": base_sha,
                    "round": round_, "kind": kind, "id": ident}
            written.add(state_file_name(kind, ident))
            write_file(storage.join(new, state_file_name(kind, ident)), tensors,
                       {META: json.dumps(meta)}, force=False, digest=False)
            # (nothing records a state file's sha256)
        if self.folder is not None:
            for old in _state_files(self.folder):
                if storage.name(old) not in written:
                    _carry(old, storage.join(new, storage.name(old)))
        if local is not None:
            _fsync_dir(local)
        out = storage.local_path(checkpoint)
        where = str(checkpoint) if out is None else str(out.resolve())
        ptr = Pointer(round_, name, base_sha, where, checkpoint_sha, checkpoint_bytes,
                      self._folder_name)
        storage.write_bytes(storage.join(self.root, POINTER),
                            json.dumps(ptr.to_json(), indent=1).encode(), force=True)
        self._pointer = ptr

    def _sweep(self, keep: set[str]) -> None:
        """Remove round folders that no pointer can reach (left by killed rounds): only
        entries this tool can prove it wrote (a folder, no link, named RRRRRR-SHA16,
        holding only state files); anything else in ``rounds/`` is left alone."""
        for name in self._round_names():
            if f"{ROUNDS}/{name}" not in keep and ROUND_NAME.fullmatch(name):
                folder = storage.join(self.root, ROUNDS, name)
                if _only_state_files(folder):
                    _remove_tree(folder)

    def tidy(self) -> None:
        """After the checkpoint is published: keep the newest and the previous folder."""
        ptr = self._pointer
        if ptr is not None:
            self._sweep(keep={p for p in (ptr.folder, ptr.previous) if p})


def _completed(ptr: Pointer, base_header: Header, base_bytes: int | None) -> bool:
    """The pointer's round published its checkpoint: it exists with the recorded sha256, or
    the base being ingested was merged from it."""
    if any(c.sha256 == ptr.checkpoint_sha256 for c in base_header.children):
        return True
    try:
        p = location(ptr.checkpoint_path)
    except FedrcError:  # a scheme this tool does not store to: never contacted
        return False
    found = storage.info(p)  # hashed only when it has the recorded size
    if found is None:
        return False
    if ptr.checkpoint_bytes is not None:
        fits = found.size == ptr.checkpoint_bytes
    else:  # an older pointer: an edge checkpoint holds the model and at most two state
        # tensors a parameter (at most 4x the base's bytes) and a bounded header
        fits = base_bytes is not None and found.size <= 4 * base_bytes + MAX_HEADER_BYTES
    return fits and storage.sha256(p) == ptr.checkpoint_sha256


def _only_state_files(folder: Location) -> bool:
    """A real folder holding nothing but regular state files (``KIND-ID.safetensors``)."""
    local = storage.local_path(folder)
    if local is None:
        return all(STATE_NAME.fullmatch(storage.name(f)) for f in storage.find(str(folder), ""))
    if local.is_symlink() or not local.is_dir():
        return False
    return all(e.is_file(follow_symlinks=False) and STATE_NAME.fullmatch(e.name)
               for e in os.scandir(local))


def _state_files(folder: Location) -> list[Location]:
    local = storage.local_path(folder)
    if local is not None:
        return sorted(local.glob("*-*.safetensors"))
    return [f for f in storage.find(str(folder), ".safetensors")
            if "/" not in str(f)[len(str(folder).rstrip("/")) + 1:]]


def _carry(old: Location, new: Location) -> None:
    """A state this round did not touch, into the new folder: a hard link, or in an object
    store a server-side copy."""
    src, dst = storage.local_path(old), storage.local_path(new)
    if src is not None and dst is not None:
        os.link(src, dst)
    else:
        storage.copy(str(old), str(new))


def _remove_tree(folder: Location) -> None:
    local = storage.local_path(folder)
    if local is not None:
        shutil.rmtree(local, ignore_errors=True)
    else:
        storage.remove(folder, recursive=True)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
