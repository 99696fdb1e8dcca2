"""Atomic outputs: the early write-back of a large output, and its failures."""

from __future__ import annotations

import errno
import hashlib
import os
from pathlib import Path

import pytest

from fedrc_edge.errors import FedrcError
from fedrc_edge.files.atomic import AtomicFile


def test_a_large_output_is_written_back_early_and_whole(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every ``flush_every`` bytes a write-back of the temp file starts on a helper thread
    (at most one at a time); the output is every byte written, its digest theirs, and the
    final fsync still runs."""
    synced: list[tuple[str, int]] = []
    real_fdatasync, real_fsync = os.fdatasync, os.fsync
    monkeypatch.setattr(os, "fdatasync",
                        lambda fd: (synced.append(("fdatasync", fd)), real_fdatasync(fd))[1])
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(("fsync", fd)), real_fsync(fd))[1])
    out = AtomicFile(tmp_path / "big.bin", flush_every=1 << 16)
    pieces = [bytes([i]) * 40_000 for i in range(20)]
    for p in pieces:
        out.write(p)
    early = [s for s in synced if s[0] == "fdatasync"]
    assert 1 <= len(early) <= 20 * 40_000 // (1 << 16)
    sha = out.commit(digest=True)
    assert synced[-2][0] == "fsync"  # the file's (then its folder's)
    data = (tmp_path / "big.bin").read_bytes()
    assert data == b"".join(pieces)
    assert sha == hashlib.sha256(data).hexdigest()
    assert list(tmp_path.iterdir()) == [tmp_path / "big.bin"]


def test_small_outputs_and_no_write_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(os, "fdatasync", lambda fd: calls.append(fd))
    small = AtomicFile(tmp_path / "small.bin")
    small.write(b"x" * 1000)
    small.commit()
    off = AtomicFile(tmp_path / "off.bin", flush_every=None)
    off.write(b"y" * (1 << 20))
    off.commit()
    assert calls == []
    assert (tmp_path / "off.bin").read_bytes() == b"y" * (1 << 20)


def test_a_failing_write_back_is_the_outputs_failure(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A disk error in the early write-back refuses the output (one clear error naming it,
    nothing published, no temp file left); abandoning an output does not raise it."""
    def broken(fd: int) -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(os, "fdatasync", broken)
    out = AtomicFile(tmp_path / "g.bin", flush_every=1024)
    out.write(b"z" * 4096)
    with pytest.raises(FedrcError, match=r"cannot write .*g\.bin: Input/output error"):
        out.commit()
    out.abort()
    assert list(tmp_path.iterdir()) == []
    other = AtomicFile(tmp_path / "h.bin", flush_every=1024)
    other.write(b"z" * 4096)
    other.abort()
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_right_after_publishing_stays_an_interrupt(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C landing just after ``publish`` closed the temp file (seen in CI: ingest's
    first statistics cache entry had just appeared): the cleanup's ``abort`` does not close
    the file number again, so the interrupt is not replaced by "Bad file descriptor"; the
    output is in place, whole."""
    from fedrc_edge.files import atomic

    out = AtomicFile(tmp_path / "cache.json")
    out.write(b"{}")
    out.seal()
    real_close = os.close

    def close_then_interrupt(fd: int) -> None:
        real_close(fd)
        monkeypatch.setattr(atomic.os, "close", real_close)
        raise KeyboardInterrupt

    monkeypatch.setattr(atomic.os, "close", close_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        try:
            out.publish()
        finally:
            out.abort()  # what a with-block's cleanup does
    assert (tmp_path / "cache.json").read_bytes() == b"{}"
    assert list(tmp_path.iterdir()) == [tmp_path / "cache.json"]
