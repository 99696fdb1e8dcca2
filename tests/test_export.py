"""`fedrc export`: the ONNX model, run in onnxruntime on real frames, gives the PyTorch
logits (max abs difference <= 1e-4), and carries its preprocessing in its metadata."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import load_state_dict, read_header
from fedrc_edge.models import build_model
from fedrc_edge.vehicle_logs.reader import VehicleLog

from .helpers import trained_global


@pytest.fixture(scope="module")
def global_ckpt(tmp_path_factory: pytest.TempPathFactory, example_logs: Path) -> Path:
    return trained_global(tmp_path_factory.mktemp("export"), example_logs, "72x96", 2)


def _inputs(images: list[np.ndarray], meta: dict[str, str]) -> np.ndarray:
    """The preprocessing as the ONNX metadata states it, written here from that text."""
    h, w = json.loads(meta["fedrc.input_size"])
    mean = np.array(json.loads(meta["fedrc.mean"]), np.float32).reshape(3, 1, 1)
    std = np.array(json.loads(meta["fedrc.std"]), np.float32).reshape(3, 1, 1)
    batch = []
    for img in images:
        rgb = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        batch.append((rgb.transpose(2, 0, 1) / 255.0 - mean) / std)
    return np.stack(batch).astype(np.float32)


def _frames(example_logs: Path, camvid: Path | None) -> list[np.ndarray]:
    out = [f.image for f in VehicleLog(next(example_logs.glob("test/*/*.mcap"))).frames()][:2]
    if camvid is not None:
        for p in sorted((camvid / "test").glob("*.png"))[:2]:
            out.append(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB))
    return out


def test_onnx_matches_pytorch_on_real_frames(global_ckpt: Path, tmp_path: Path,
                                             example_logs: Path,
                                             capfd: pytest.CaptureFixture[str]) -> None:
    from .conftest import CAMVID

    camvid = CAMVID if (CAMVID / "test").is_dir() else None
    path = tmp_path / "model.onnx"
    capfd.readouterr()
    assert main(["export", str(global_ckpt), "--onnx", str(path)]) == 0
    noise = capfd.readouterr().err  # the exporter's torchvision and pytree notes held back
    assert "torchvision" not in noise and "FutureWarning" not in noise, noise
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    meta = {p.key: p.value for p in proto.metadata_props}
    header = read_header(global_ckpt).to_json()
    assert meta["fedrc.label_space"] == "camvid11"
    assert json.loads(meta["fedrc.input_size"]) == [72, 96]
    assert json.loads(meta["fedrc.classes"])[3] == "road"
    x = _inputs(_frames(example_logs, camvid), meta)
    assert len(x) == (4 if camvid else 2)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (logits,) = session.run(["logits"], {"image": x})  # a batch: the batch axis is dynamic
    model = build_model(header["model"]["name"], header["model"]["num_classes"]).eval()
    model.load_state_dict(load_state_dict(global_ckpt))
    with torch.no_grad():
        expect = model(torch.from_numpy(x)).numpy()
    assert logits.shape == (len(x), 11, 72, 96)
    assert float(np.abs(logits - expect).max()) <= 1e-4


def test_torchscript_and_refusals(global_ckpt: Path, tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "model.pt"
    assert main(["export", str(global_ckpt), "--torchscript", str(path), "--json"]) == 0
    extra = {"fedrc.json": ""}
    scripted = torch.jit.load(str(path), _extra_files=extra)
    meta = json.loads(extra["fedrc.json"])
    assert meta["fedrc.model"] == "deeplabv3plus-tiny"
    x = torch.rand(1, 3, 72, 96)
    model = build_model("deeplabv3plus-tiny", 11).eval()
    model.load_state_dict(load_state_dict(global_ckpt))
    with torch.no_grad():
        assert torch.allclose(scripted(x), model(x), atol=1e-5)
    capsys.readouterr()
    assert main(["export", str(global_ckpt), "--torchscript", str(path)]) == 3  # no clobber
    assert "exists; pass --force" in capsys.readouterr().err
    assert main(["export", str(global_ckpt)]) == 3
    assert main(["export", str(global_ckpt), "--onnx", str(global_ckpt), "--force"]) == 2
