"""Atomic output files: temp file in the target's folder, fsync, then a no-clobber link or
(with ``force``) a rename. A reader never sees a half-written output."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

from .errors import FedrcError

HASH_CHUNK = 1 << 20


class AtomicFile:
    def __init__(self, path: str | Path, force: bool = False) -> None:
        self.path = Path(path)
        self.force = force
        if self.path.exists() and not force:
            raise FedrcError(f"{self.path} exists; pass --force to overwrite it")
        parent = self.path.parent
        if not parent.is_dir():
            raise FedrcError(f"{parent} is not a folder")
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=parent)
        self._fd = fd
        self._tmp = Path(tmp)
        self._done = False

    def write(self, data: bytes | memoryview) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def pwrite(self, data: bytes, offset: int) -> None:
        os.pwrite(self._fd, data, offset)

    def commit(self) -> None:
        os.fsync(self._fd)
        os.close(self._fd)
        self._done = True
        try:
            if self.force:
                os.replace(self._tmp, self.path)
            else:
                try:
                    os.link(self._tmp, self.path)
                except FileExistsError as exc:
                    raise FedrcError(f"{self.path} exists; pass --force to overwrite it") from exc
                finally:
                    self._tmp.unlink(missing_ok=True)
        finally:
            self._tmp.unlink(missing_ok=True)
        dfd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def abort(self) -> None:
        if not self._done:
            os.close(self._fd)
            self._done = True
        self._tmp.unlink(missing_ok=True)


def write_bytes(path: str | Path, data: bytes, force: bool = False) -> None:
    out = AtomicFile(path, force=force)
    try:
        out.write(data)
        out.commit()
    except BaseException:
        out.abort()
        raise


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()
