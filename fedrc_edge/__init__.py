"""fedrc-edge: hierarchical federated segmentation with FedRC aggregation weights.

The supported library API (the CLI is a thin layer over it, making the same decisions):

- ``init_global(out, model, label_space, strategy)``: the round-0 global checkpoint.
- ``ingest(logdirs, base, out, IngestOptions(edge_id, TrainConfig(...)))``: an edge's round.
- ``merge(edge_paths, out, MergeOptions(base_path=...))``: the cloud's round.
  These three return what they wrote: ``path``, ``sha256`` and the typed ``header``
  (``formats.header.Header``); ``merge``'s result adds its ``warnings``.
- ``evaluate(checkpoint, logdirs)``: mIoU, mPrecision, mRecall, mF1 (both definitions).
- ``predict(checkpoint, logdirs, out)``: a Foxglove-ready MCAP of predictions.
- ``export(checkpoint, onnx_path)``: the model as vehicles run it (ONNX / TorchScript).
- ``build_model(name, num_classes)``, ``preprocess(image, mask, space, size)``,
  ``load_state_dict(path)``, ``read_header(path)`` (the typed header; ``.to_json()`` the
  JSON object as written), ``make_strategy(name)``.

Everything is imported on first use, so ``import fedrc_edge`` does not import torch. No
module has the name of a function of this API: the edge's round is
``fedrc_edge.edge.edge_round``, the cloud's ``fedrc_edge.cloud.cloud_round`` (see
docs/architecture.md for the map).
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

__version__ = "0.1.0"

_API = {
    "init_global": "cloud.first_global", "ingest": "edge.edge_round",
    "IngestOptions": "edge.edge_round", "merge": "cloud.cloud_round",
    "MergeOptions": "cloud.cloud_round", "evaluate": "applications.evaluation",
    "predict": "applications.prediction", "PredictOptions": "applications.prediction",
    "export": "applications.model_export", "build_model": "models",
    "preprocess": "edge.frames", "load_state_dict": "formats.checkpoint",
    "read_header": "formats.checkpoint", "make_strategy": "strategies",
    "TrainConfig": "edge.training",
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

