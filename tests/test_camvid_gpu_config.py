"""experiments/camvid-gpu.toml, the paper's own configuration (ResNet-50 DeepLabv3+, the
table's twelve entries, an ImageNet-style encoder file), runs: two rounds on the CPU at
32x32 on the bundled logs, with a backbone file in torchvision's format, its first entry
(FedAvg: shard 1 of 12, to keep the suite's time) trained through init, ingest, merge and
evaluate. Every entry is parsed. (Issue 45: the command for a GPU, smoked where none is.)
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest
import safetensors.torch

from fedrc_edge.cli import main
from fedrc_edge.models import build_model

GPU = Path(__file__).parents[1] / "experiments" / "camvid-gpu.toml"

pytestmark = pytest.mark.slow


def _set(text: str, key: str, value: str) -> str:
    """The file's top-level ``key`` (commented out or not) set to ``value``."""
    new, n = re.subn(rf"(?m)^#? ?{key} = .*$", f"{key} = {value}", text, count=1)
    assert n == 1, key
    return new


def test_the_gpu_configuration_runs_two_rounds_on_the_cpu(tmp_path: Path,
                                                          example_logs: Path) -> None:
    backbone = tmp_path / "resnet50.safetensors"  # torchvision's names, as a user saves it
    state = build_model("deeplabv3plus-resnet50", 11).backbone.state_dict()
    safetensors.torch.save_file({k: v.contiguous() for k, v in state.items()}, str(backbone))
    text = GPU.read_text()
    assert text.count("[[strategy]]") == 12
    for key, value in (("logs", f'"{example_logs}"'), ("test", f'"{example_logs / "city-a"}"'),
                       ("out", f'"{tmp_path / "out"}"'), ("backbone_weights", f'"{backbone}"'),
                       ("input_size", "[32, 32]"), ("rounds", "2"), ("seeds", "[0]"),
                       ("local_epochs", "1"), ("edge_rounds", "1"), ("device", '"cpu"')):
        text = _set(text, key, value)
    exp = tmp_path / "gpu-smoke.toml"
    exp.write_text(text)
    assert main(["simulate", str(exp), "--shard", "1/12"]) == 0
    with open(tmp_path / "out" / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if not r["group"] and r["definition"] == "paper"]
    assert {(r["strategy"], r["round"]) for r in rows} == {
        ("FedAvg", str(r)) for r in (1, 2)}
    g0 = next((tmp_path / "out").glob("FedAvg-seed0/global-r000.fedrc"))
    got = safetensors.torch.load_file(str(g0))
    assert all(bool((got[f"backbone.{k}"] == v).all()) for k, v in state.items()
               if v.is_floating_point())  # the encoder started from the file
