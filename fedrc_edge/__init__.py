"""fedrc-edge: hierarchical federated segmentation with FedRC aggregation weights.

``fedrc_edge.load_state_dict("G.fedrc")`` gives a checkpoint's plain torch state dict.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["__version__", "load_state_dict", "read_header"]


def __getattr__(name: str) -> Any:  # lazy, so that `fedrc --version` does not import torch
    if name in ("load_state_dict", "read_header"):
        from . import checkpoint

        return getattr(checkpoint, name)
    raise AttributeError(name)
