"""Errors the tool reports to users as one line, with their exit status."""

from __future__ import annotations


class FedrcError(Exception):
    """Bad or inconsistent input: reported as ``error: ...`` with exit status 3."""

    exit_code = 3


class UsageError(FedrcError):
    """Wrong use of a command (contradicting flags and the like): exit status 2."""

    exit_code = 2


class ClaimError(FedrcError):
    """A checkpoint whose claims contradict themselves or the model (exit 3). ``field``
    names the header field or tensor."""

    def __init__(self, where: str, field: str, message: str) -> None:
        super().__init__(f"{where}: {field}: {message}")
        self.field = field
