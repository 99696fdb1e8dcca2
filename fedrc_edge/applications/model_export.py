"""`fedrc export`: the global model as the vehicles run it — ONNX (and TorchScript), with the
preprocessing a vehicle must apply recorded in the file's own metadata.

Input ``image``: float32 N x 3 x H x W, RGB, ``(pixel / 255 - mean) / std`` after a bilinear
resize to the recorded input size; output ``logits``: N x C x H x W (argmax over C gives
train ids of the recorded label space). ONNX needs the ``onnx`` extra
(`pip install fedrc-edge[onnx]`).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch

from .. import __version__
from ..edge.frames import IMAGENET_MEAN, IMAGENET_STD
from ..errors import FedrcError
from ..files import storage
from ..files.guards import check_output
from ..formats.header import Header
from ..formats.signing import Roster
from ..maths.labels import SPACES
from ..models.from_checkpoint import load_checkpoint_model

OPSET = 18


@dataclass(frozen=True)
class Exported:
    """What was written, and the preprocessing recorded in it."""

    onnx: str | None
    torchscript: str | None
    metadata: dict[str, str]

    def to_json(self) -> dict[str, object]:
        return {"onnx": self.onnx, "torchscript": self.torchscript, "metadata": self.metadata}


def preprocessing_metadata(header: Header, sha256: str) -> dict[str, str]:
    """String key/value pairs (ONNX ``metadata_props``, TorchScript ``extra_files``)."""
    m = header.model
    return {
        "fedrc.model": m.name,
        "fedrc.label_space": m.label_space,
        "fedrc.classes": json.dumps(list(SPACES[m.label_space].classes)),
        "fedrc.input_size": json.dumps(list(m.input_size)),
        "fedrc.input": "image: float32 NCHW RGB, bilinear resize to input_size, "
                       "(pixel / 255 - mean) / std; output logits: NCHW, argmax over C",
        "fedrc.mean": json.dumps(list(IMAGENET_MEAN)),
        "fedrc.std": json.dumps(list(IMAGENET_STD)),
        "fedrc.checkpoint_sha256": sha256,
        "fedrc.round": str(header.round),
        "fedrc.version": __version__,
    }


def export(checkpoint: str | Path, onnx_path: str | Path | None = None,
           torchscript_path: str | Path | None = None, force: bool = False,
           roster: Roster | None = None) -> Exported:
    """Write the checkpoint's model as ONNX and/or TorchScript (atomic, no clobber). The
    checkpoint's signature is verified first; with ``roster``, its signer must be the key
    registered for its id."""
    if onnx_path is None and torchscript_path is None:
        raise FedrcError("nothing to export: give --onnx and/or --torchscript")
    for out in (onnx_path, torchscript_path):
        if out is not None:
            check_output(out, [checkpoint], force)
    loaded = load_checkpoint_model(checkpoint, roster)
    header, model = loaded.header, loaded.model
    meta = preprocessing_metadata(header, loaded.sha256)
    model.eval()
    example = torch.zeros(1, 3, *header.model.input_size)
    if onnx_path is not None:
        storage.write_bytes(storage.location(onnx_path), _onnx_bytes(model, example, meta),
                            force=force)
    if torchscript_path is not None:
        storage.write_bytes(storage.location(torchscript_path),
                            _torchscript_bytes(model, example, meta), force=force)
    return Exported(None if onnx_path is None else str(onnx_path),
                    None if torchscript_path is None else str(torchscript_path), meta)


def _onnx_bytes(model: torch.nn.Module, example: torch.Tensor, meta: dict[str, str]) -> bytes:
    try:
        import onnx
    except ImportError as exc:
        raise FedrcError("ONNX export needs the onnx extra: pip install 'fedrc-edge[onnx]' "
                         "(in a clone of this repository: .venv/bin/pip install '.[onnx]')"
                         ) from exc
    batch = torch.export.Dim("batch", min=1, max=64)
    # The exporter says, through its own logger, that torchvision's detection ops cannot be
    # registered (torchvision is not installed, and this model has none of them), and
    # torch's pytree warns about its own deprecated LeafSpec check: noise to a user, so
    # both are held back here. Anything else the exporter warns about still shows.
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(sys.stderr), \
            warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)",
                                category=FutureWarning)
        # the exporter narrates on stdout; stdout is --json's
        path = Path(tmp) / "model.onnx"
        try:
            torch.onnx.export(model, (example,), str(path), input_names=["image"],
                              output_names=["logits"], dynamic_shapes=({0: batch},),
                              opset_version=OPSET, dynamo=True, verbose=False)
        finally:
            registration.setLevel(level)
        proto = onnx.load(str(path))
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "fedrc-edge"
    proto.producer_version = __version__
    data: bytes = proto.SerializeToString()
    return data


def _torchscript_bytes(model: torch.nn.Module, example: torch.Tensor, meta: dict[str, str]
                       ) -> bytes:
    with torch.no_grad():
        traced = torch.jit.trace(model, example)
    buf = io.BytesIO()
    torch.jit.save(traced, buf, _extra_files={"fedrc.json": json.dumps(meta)})
    return buf.getvalue()
