"""Atomic output files: temp file in the target's folder, fsync, then a no-clobber link or
(with ``force``) a rename. A reader never sees a half-written output."""

from __future__ import annotations

import fcntl
import hashlib
import os
import stat
import tempfile
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import BinaryIO

from ..errors import FedrcError

HASH_CHUNK = 1 << 20
FLUSH_EVERY = 32 << 20  # bytes written between two early write-backs (see AtomicFile)


class AtomicFile:
    """One output being written. The temp file is locked (``flock``) while it is written, so
    a later writer of the same output can tell a dead writer's leftover from a live one's and
    sweeps only the former.

    Every ``flush_every`` bytes written, a helper thread asks the disk to write back what
    the file holds so far (``fdatasync``) while the writer goes on, so that the final fsync
    has only the last bytes left to wait for: on a 154 MiB checkpoint the fsync at the end
    had cost as much as writing it (docs/benchmarks.md). None: no early write-back."""

    def __init__(self, path: str | Path, force: bool = False, mode: int | None = None,
                 flush_every: int | None = FLUSH_EVERY) -> None:
        self._no_write_back_yet(flush_every)
        self.path = Path(path)
        self.where = str(self.path)
        self.force = force
        parent = self.path.parent
        if not parent.is_dir():
            raise FedrcError(f"{parent} is not a folder")
        sweep_stale_temps(self.path)  # first: a writer killed after publishing left one too
        if self.path.exists() and not force:
            raise FedrcError(f"{self.path} exists; pass --force to overwrite it")
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=parent)
        self._fd = fd
        self._tmp = Path(tmp)
        self._done = False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.fchmod(fd, mode if mode is not None else 0o666 & ~_umask())
        except BaseException:
            self.abort()
            raise

    def tell(self) -> int:
        """The write position (writers such as MCAP's record offsets with it)."""
        return os.lseek(self._fd, 0, os.SEEK_CUR)

    def size(self) -> int:
        """Bytes written so far."""
        return os.fstat(self._fd).st_size

    def hash_prefix(self, sync: bool = False) -> hashlib._Hash:
        """SHA-256 state over every byte written so far (read back from the page cache);
        with ``sync``, those bytes are made durable (fsync) on this thread while a second
        one hashes them (``seal``'s digest; and a file signed over its hash, a few bytes
        more to write, then waits for the disk once, not after the hash)."""
        if not sync:
            return _sha256_state(open(self._tmp, "rb"))  # noqa: SIM115 - closed by the callee
        with ThreadPoolExecutor(max_workers=1) as hashing:
            pending = hashing.submit(_sha256_state, open(self._tmp, "rb"))  # noqa: SIM115
            self._fsync()
            return pending.result()

    def write(self, data: bytes | memoryview) -> None:
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                self._unflushed += n
                view = view[n:]
        except OSError as exc:  # named by the output, never by its temp file
            raise FedrcError(f"cannot write {self.where}: {exc.strerror}") from exc
        if self.flush_every is not None and self._unflushed >= self.flush_every:
            self._write_back()

    def _no_write_back_yet(self, flush_every: int | None) -> None:
        self.flush_every = flush_every
        self._unflushed = 0
        self._flusher: ThreadPoolExecutor | None = None
        self._flushing: Future[None] | None = None

    def _write_back(self) -> None:
        """Start writing back what the file holds, unless a write-back is still running."""
        if self._flushing is not None and not self._flushing.done():
            return
        self._end_write_back()
        if self._flusher is None:
            self._flusher = ThreadPoolExecutor(max_workers=1,
                                               thread_name_prefix="fedrc-write-back")
        self._unflushed = 0
        self._flushing = self._flusher.submit(os.fdatasync, self._fd)

    def _end_write_back(self, stop: bool = False) -> None:
        """Wait for the running write-back (its failure is this output's); with ``stop``,
        end the helper thread too."""
        running, self._flushing = self._flushing, None
        try:
            if running is not None:
                running.result()
        except OSError as exc:
            raise FedrcError(f"cannot write {self.where}: {exc.strerror}") from exc
        finally:
            if stop and self._flusher is not None:
                self._flusher.shutdown(wait=True)
                self._flusher = None

    def pwrite(self, data: bytes, offset: int) -> None:
        os.pwrite(self._fd, data, offset)

    def commit(self, digest: bool = False) -> str | None:
        """Make the file durable and visible; with ``digest``, also return its sha256."""
        sha = self.seal(digest)
        self.publish()
        return sha

    def seal(self, digest: bool = False) -> str | None:
        """Make the temp file durable (fsync) without publishing it; with ``digest``, return
        its sha256, computed from the page cache on a second thread while fsync waits for
        the disk. The temp file stays locked until ``publish`` or ``abort``."""
        if not digest:
            self._fsync()
            return None
        return self.hash_prefix(sync=True).hexdigest()

    def _fsync(self) -> None:
        self._end_write_back(stop=True)
        try:
            os.fsync(self._fd)
        except OSError as exc:
            raise FedrcError(f"cannot write {self.where}: {exc.strerror}") from exc

    def publish(self) -> None:
        """Put the sealed file in place: a no-clobber link, or with ``force`` a rename."""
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
            self._close()
        dfd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def abort(self) -> None:
        """Remove the temp file; the output is left as it was."""
        try:
            self._end_write_back(stop=True)
        except FedrcError:
            pass  # the output is abandoned: its write-back's failure does not matter
        self._close()
        self._tmp.unlink(missing_ok=True)

    def _close(self) -> None:
        """Close the temp file once: marked closed first, so that a Ctrl-C landing right
        after the close (the output just published, say) cannot make ``abort`` close the
        number again, and its EBADF replace the interrupt."""
        if not self._done:
            self._done = True
            os.close(self._fd)


def _umask() -> int:
    """The process's umask (read by setting it, then restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sweep_stale_temps(path: Path) -> list[Path]:
    """Remove temp files of ``path`` left by writers that died (their lock is gone): one
    killed while writing, or between publishing the output (its link) and removing the
    temp file. Only regular files are ours: a FIFO, a device or a link planted under such a
    name is left alone (opened without blocking or following, never read)."""
    removed = []
    for tmp in path.parent.glob(f".{_glob_escape(path.name)}.*.tmp"):
        try:
            fd = os.open(tmp, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | os.O_NOCTTY)
        except OSError:
            continue
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)  # a live writer holds it
            continue
        try:
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
        finally:
            os.close(fd)
    return removed


def _glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def write_bytes(path: str | Path, data: bytes, force: bool = False, mode: int | None = None
                ) -> None:
    """Write ``data`` to ``path`` atomically (optionally with a file mode)."""
    write_all(AtomicFile(path, force=force, mode=mode), data)


def write_all(out: AtomicFile, data: bytes) -> None:
    """All of ``data`` into an output being written, then commit it (or abort it on any
    failure)."""
    try:
        out.write(data)
        out.commit()
    except BaseException:
        out.abort()
        raise


def _sha256_state(fh: BinaryIO) -> hashlib._Hash:
    """The SHA-256 state over the rest of ``fh``, which it closes."""
    with fh:
        h = hashlib.sha256()
        while chunk := fh.read(HASH_CHUNK):
            h.update(chunk)
        return h


def sha256_file(path: str | Path) -> str:
    return _sha256_state(open(path, "rb")).hexdigest()  # noqa: SIM115 - closed by the callee
