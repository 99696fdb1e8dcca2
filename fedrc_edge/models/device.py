"""Which torch device a command runs its model on."""

from __future__ import annotations

import torch

from ..errors import FedrcError, UsageError


def pick_device(name: str) -> torch.device:
    """``auto`` (CUDA when there is one, else the CPU) or a torch device name; asking for
    CUDA without one is an error, not a silent fall back to the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise FedrcError("--device cuda asked for, but no CUDA device is available")
    try:
        return torch.device(name)
    except RuntimeError as exc:
        raise UsageError(f"unknown device {name!r}") from exc
