"""fedrc-edge: hierarchical federated segmentation with FedRC aggregation weights.

The supported library API (the CLI is a thin layer over it, making the same decisions):

- ``init_global(out, model, label_space, strategy)``: the round-0 global checkpoint.
- ``ingest(logdirs, base, out, IngestOptions(edge_id, TrainConfig(...)))``: an edge's round.
- ``merge(edge_paths, out, MergeOptions(base_path=...))``: the cloud's round.
- ``evaluate(checkpoint, logdirs)``: mIoU, mPrecision, mRecall, mF1 (both definitions).
- ``predict(checkpoint, logdirs, out)``: a Foxglove-ready MCAP of predictions.
- ``export(checkpoint, onnx_path)``: the model as vehicles run it (ONNX / TorchScript).
- ``build_model(name, num_classes)``, ``preprocess(image, mask, space, size)``,
  ``load_state_dict(path)``, ``read_header(path)``, ``make_strategy(name)``.

Everything is imported on first use, so ``import fedrc_edge`` does not import torch. The
names ``ingest``, ``merge``, ``evaluate``, ``predict`` and ``export`` are the functions even
once their modules are loaded (those modules: ``importlib.import_module("fedrc_edge.merge")``).
"""

from __future__ import annotations

import sys
import types
from importlib import import_module
from typing import Any

__version__ = "0.1.0"

_API = {
    "init_global": "init_global", "ingest": "ingest", "IngestOptions": "ingest",
    "merge": "merge", "MergeOptions": "merge", "evaluate": "evaluate", "predict": "predict",
    "PredictOptions": "predict", "export": "export", "build_model": "models",
    "preprocess": "frames", "load_state_dict": "checkpoint", "read_header": "checkpoint",
    "make_strategy": "strategies", "TrainConfig": "training",
}
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'fedrc_edge' has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


class _Package(types.ModuleType):
    """Loading a submodule binds it as an attribute of its package; for the API names that
    are also module names, the function stays the attribute."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _API and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
