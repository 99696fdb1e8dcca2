"""Provenance records: who wrote a file, from what, how."""

from __future__ import annotations

import os
import shlex
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import __version__
from ..errors import FedrcError
from ..files import storage

if TYPE_CHECKING:  # the records are imported where they are made: `fedrc --version`
    from .header import InputRecord, Provenance  # records its command line, no header

_command: list[str] | None = None


def set_command(args: list[str]) -> None:
    """Record the command line being run (the CLI calls this with its arguments)."""
    global _command
    _command = ["fedrc", *args]


def created_at() -> str:
    """UTC time in ISO 8601; SOURCE_DATE_EPOCH pins it for reproducible files."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = (
        datetime.fromtimestamp(int(epoch), tz=UTC)
        if epoch and epoch.isdigit()
        else datetime.now(tz=UTC)
    )
    return when.isoformat(timespec="seconds").replace("+00:00", "Z")


def file_input(role: str, path: str | Path, sha256: str | None = None) -> InputRecord:
    """One input of a command as provenance records it: its path or URL as given, the
    sha256 of the bytes read and their count."""
    from .header import InputRecord

    p = storage.location(path)
    found = storage.info(p)
    if found is None:
        raise FedrcError(f"{p}: no such file")
    return InputRecord(role, str(p), sha256 or storage.sha256(p), found.size)


def _torch_version() -> str:
    import torch  # by the time a file records provenance, torch is loaded anyway

    return str(torch.__version__)


def provenance(
    config: dict[str, Any],
    inputs: list[InputRecord],
    seed: int | None = None,
    device: str = "cpu",
) -> Provenance:
    """The provenance record of a file being written now, by this command line."""
    from .header import Provenance

    return Provenance("fedrc-edge", __version__, created_at(),
                      shlex.join(_command or [Path(sys.argv[0]).name, *sys.argv[1:]]),
                      config, seed, _torch_version(), device, tuple(inputs))
