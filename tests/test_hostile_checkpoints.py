"""Checkpoints that used to end in an internal error (exit 1) in `evaluate`, `ingest` and
`init`: each is now one `error:` line with exit 3. Attack files are written with the
official safetensors package, which checks nothing of ours."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import safetensors.torch
import torch

from fedrc_edge.cli import main

from .helpers import header, model_tensors


def _global(tmp_path: Path, name: str, tensors: dict[str, torch.Tensor], **kw: Any) -> Path:
    h = header(kind="global", ident="cloud", round_=0, **kw)
    h.update(stats=None, children=[], base=None)
    p = tmp_path / name
    safetensors.torch.save_file(tensors, str(p), metadata={"fedrc": json.dumps(h)})
    return p


def _one_error(capsys: pytest.CaptureFixture[str], *words: str) -> None:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "internal" not in err[0], err
    for w in words:
        assert w in err[0], (w, err[0])


def test_models_that_do_not_fit_are_refused(tmp_path: Path, example_logs: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    wrong_shape = model_tensors(0.01)
    wrong_shape["classifier.weight"] = torch.zeros(11, 32, 1, 1)
    missing = model_tensors(0.01)
    del missing["classifier.bias"]
    nan = model_tensors(0.01)
    nan["classifier.bias"][3] = float("nan")
    cases = {
        "shape": (wrong_shape, {}, "'classifier.weight': shape [11, 32, 1, 1]"),
        "missing": (missing, {}, "'classifier.bias': missing"),
        "nan": (nan, {}, "non-finite values"),
        "classes": (model_tensors(0.01, classes=19), {"model": {
            "name": "deeplabv3plus-tiny", "num_classes": 19, "label_space": "camvid11",
            "input_size": [64, 96]}}, "model.num_classes: 19 contradicts label space"),
    }
    for name, (tensors, kw, words) in cases.items():
        g = _global(tmp_path, f"{name}.fedrc", tensors, **kw)
        capsys.readouterr()
        assert main(["evaluate", str(g), str(example_logs / "test"), "--device", "cpu"]) == 3
        _one_error(capsys, str(g), words)
        if name == "nan":
            continue  # a NaN base still trains into a NaN edge, which merge refuses
        assert main(["ingest", str(example_logs / "city-a"), "--base", str(g), "--edge-id",
                     "a", "--out", str(tmp_path / f"e-{name}.fedrc")]) == 3
        _one_error(capsys, str(g))
        assert not (tmp_path / f"e-{name}.fedrc").exists()


def test_a_label_space_the_model_does_not_predict(tmp_path: Path, example_logs: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    g = _global(tmp_path, "g.fedrc", model_tensors(0.01))
    assert main(["evaluate", str(g), str(example_logs / "test"), "--label-space",
                 "cityscapes-labelid", "--device", "cpu"]) == 3
    _one_error(capsys, "cityscapes-labelid", "camvid11")


class Payload:
    """Any object a pickle would rebuild; torch's weights_only loader refuses it."""


def test_a_pickled_backbone_is_refused_in_one_line(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "evil.pth"
    torch.save({"conv1.weight": torch.zeros(1), "payload": Payload()}, p)
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--backbone-weights", str(p), "--out", str(tmp_path / "g.fedrc")]) == 3
    _one_error(capsys, "not a loadable torch weights file")
