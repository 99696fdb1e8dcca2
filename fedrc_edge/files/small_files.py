"""The small local files a user names (`--config` files, experiments, partitions, keys,
rosters): read only when they are regular files, and only up to a bound. A FIFO would block
the read forever and `/dev/zero` would fill memory, so both are refused before any byte is
read."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..errors import FedrcError

CONFIG_BYTES = 16 << 20  # far above any hand-written TOML file


def read_small(path: str | Path, what: str, limit: int = CONFIG_BYTES) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; anything else is refused
    with one line (exit 3)."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except FileNotFoundError:
        raise FedrcError(f"{p}: no such {what} file") from None
    except OSError as exc:
        raise FedrcError(f"{p}: cannot read the {what} file ({exc.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        if stat.S_ISDIR(st.st_mode):
            raise FedrcError(f"{p}: is a folder, where a {what} file is expected")
        raise FedrcError(f"{p}: the {what} file is not a regular file")
    with os.fdopen(fd, "rb") as fh:
        if st.st_size > limit:
            raise FedrcError(f"{p}: {st.st_size} bytes is too large for a {what} file "
                             f"(limit {limit})")
        data = fh.read(limit + 1)
    if len(data) > limit:  # it grew while read
        raise FedrcError(f"{p}: too large for a {what} file (limit {limit})")
    return data
