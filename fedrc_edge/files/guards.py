"""Checks made before any work starts, so that a mistake costs seconds, not a training run:
outputs that cannot be written, outputs that are inputs, inputs that cannot be read, and log
folders that would count drives twice or (for commands that train) a held-out split."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..errors import FedrcError, UsageError
from . import storage
from .storage import Location, location

SPLIT_NAMES = ("test", "val", "valid", "validation", "holdout", "eval")


def check_output(out: str | Path, inputs: Iterable[str | Path], force: bool,
                 what: str = "--out") -> Location:
    """``out`` can be written (its folder exists and is writable; it is no folder itself;
    it does not exist unless ``force``) and is none of ``inputs``, even with ``force``. An
    object store has no folders to check: there, only the object itself is."""
    p = location(out)
    for inp in inputs:
        if _same(p, location(inp)):
            raise UsageError(f"{what} {p} is also an input; write the output to another file")
    local = storage.local_path(p)
    if local is None:
        if storage.is_file(p) and not force:
            raise FedrcError(f"{p} exists; pass --force to overwrite it")
        if storage.is_dir(p):
            raise FedrcError(f"{what} {p} is a folder; give a file name inside it")
        return p
    return _check_local_output(local, what, force)


def _check_local_output(p: Path, what: str, force: bool) -> Path:
    if p.is_dir():
        raise FedrcError(f"{what} {p} is a folder; give a file name inside it")
    if p.exists() and not force:
        raise FedrcError(f"{p} exists; pass --force to overwrite it")
    parent = p.parent
    if not parent.is_dir():
        raise FedrcError(f"{what} {p}: the folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise FedrcError(f"{what} {p}: cannot write into {parent}")
    return p


def check_folder_writable(folder: str | Path, what: str) -> None:
    """A folder that will be written into (created if absent, under a writable parent); an
    object store's prefix needs no creating, and its permissions show at the first write."""
    p = storage.local_path(location(folder))
    if p is None:
        return
    probe = p
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise FedrcError(f"{what} {p}: cannot write into {probe}")


def check_readable(paths: Iterable[str | Path], what: str) -> None:
    """Every input exists (a file, folder, object or prefix) and, locally, is readable."""
    for loc in map(location, paths):
        p = storage.local_path(loc)
        if p is None:
            if not storage.exists(loc):
                raise FedrcError(f"{what} {loc}: no such file or folder")
            continue
        if not p.exists():
            raise FedrcError(f"{what} {p}: no such file or folder")
        if not os.access(p, os.R_OK):
            raise FedrcError(f"{what} {p}: not readable")


def check_log_folders(dirs: Sequence[str | Path]) -> None:
    """No log folder inside another given one: its drives would count twice. Every command
    that reads log folders applies this."""
    roots = [storage.canonical(location(d)) + "/" for d in dirs]
    for i, a in enumerate(roots):
        for j, b in enumerate(roots):
            if i != j and a.startswith(b):
                raise FedrcError(f"log folder {dirs[i]} is inside (or is) {dirs[j]}: its "
                                 "drives would count twice; give each folder once")


def check_not_splits(dirs: Sequence[str | Path]) -> None:
    """No log folder, and no vehicle folder in it, named like a held-out split (``test/``
    of `fedrc import`). Only commands that train apply this (``--allow-splits`` lifts it):
    reading a test split for a report or a score is what it is for."""
    for d in dirs:
        root = location(d)
        if storage.name(root).lower() in SPLIT_NAMES:
            raise FedrcError(f"{root} looks like a held-out split, not vehicle logs; pass "
                             "--allow-splits to train on it anyway")
        if storage.is_dir(root):
            for sub in storage.subfolders(root):
                if storage.name(sub).lower() in SPLIT_NAMES:
                    raise FedrcError(f"{sub} looks like a held-out split, not a vehicle "
                                     f"folder; give the edge's own folders (not {root}), or "
                                     "pass --allow-splits to train on it anyway")


def check_distinct_logs(files: Iterable[tuple[str, str]]) -> None:
    """(path, sha256) pairs: the same log (by content) twice would double its vehicle's n."""
    seen: dict[str, str] = {}
    for path, sha in files:
        first = seen.setdefault(sha, path)
        if first != path:
            raise FedrcError(f"the same log twice: {first} and {path} (sha256 {sha[:12]}...);"
                             " each drive must count once")


def _same(x: Location, y: Location) -> bool:
    a, b = storage.local_path(x), storage.local_path(y)
    if a is None or b is None:
        return storage.canonical(x) == storage.canonical(y)
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False
