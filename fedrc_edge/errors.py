"""Errors the tool reports to users as one line, with their exit status."""

from __future__ import annotations


class FedrcError(Exception):
    """Bad or inconsistent input: reported as ``error: ...`` with exit status 3."""

    exit_code = 3


class UsageError(FedrcError):
    """Wrong use of a command (contradicting flags and the like): exit status 2."""

    exit_code = 2
