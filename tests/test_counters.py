"""Counters screened like tensors (issue 47, item 3): an edge's BatchNorm
``num_batches_tracked`` may exceed its base's by at most the optimizer steps its vehicles
report (a step runs one forward pass in training mode, which adds one); 2^62 was merged
into every BatchNorm layer of the global before. The forged edges are written here from
the safetensors reader's view of an honest one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import safetensors
import safetensors.torch
import torch

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import write_checkpoint

from .helpers import two_edges


@pytest.fixture(scope="module")
def fed(tmp_path_factory: pytest.TempPathFactory, example_logs: Path) -> dict[str, Path]:
    return two_edges(tmp_path_factory.mktemp("counters"), example_logs, "--local-steps", "2",
                     "--edge-rounds", "2")


def _head(path: Path) -> dict[str, object]:
    with safetensors.safe_open(str(path), "pt") as f:
        return dict(json.loads(f.metadata()["fedrc"]))


def counters(path: Path) -> dict[str, int]:
    return {k: int(v) for k, v in safetensors.torch.load_file(str(path)).items()
            if k.endswith("num_batches_tracked")}


def forged(src: Path, out: Path, name: str | None, value: int) -> Path:
    """``src`` with one counter (None: every counter) set to ``value``."""
    tensors = safetensors.torch.load_file(str(src))
    for k in tensors:
        if k.endswith("num_batches_tracked") and (name is None or k == name):
            tensors[k] = torch.tensor(value, dtype=tensors[k].dtype)
    write_checkpoint(out, _head(src), tensors, force=True)
    return out


def reported_steps(path: Path) -> int:
    kids = _head(path)["children"]
    assert isinstance(kids, list)
    return int(sum(c["steps"] for c in kids))


def test_honest_counters_are_within_the_reported_steps(fed: dict[str, Path]) -> None:
    base = counters(fed["g0"])
    for e in ("a", "b"):
        grown = {k: v - base[k] for k, v in counters(fed[e]).items()}
        assert grown and all(0 < g <= reported_steps(fed[e]) for g in grown.values()), grown


@pytest.mark.parametrize("value", [2 ** 62, -1])
def test_a_forged_counter_is_refused_naming_the_tensor(
        fed: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        value: int) -> None:
    name = sorted(counters(fed["b"]))[3]
    bad = forged(fed["b"], tmp_path / "b.fedrc", name, value)
    capsys.readouterr()
    assert main(["merge", str(fed["a"]), str(bad), "--base", str(fed["g0"]),
                 "--out", str(tmp_path / "g1.fedrc")]) == 3
    err = capsys.readouterr().err
    want = f"counter {value} where the base has 0" if value > 0 else f"counter {value} is " \
        "negative"
    assert err.startswith(f"error: {bad}: tensor {name!r}: {want}"), err
    assert not (tmp_path / "g1.fedrc").exists()


def test_the_bound_is_the_reported_steps_to_the_step(fed: dict[str, Path],
                                                     tmp_path: Path) -> None:
    """base + reported steps is merged; one more is refused (the boundary)."""
    base = counters(fed["g0"])
    assert set(base.values()) == {0}
    steps = reported_steps(fed["b"])
    at = forged(fed["b"], tmp_path / "at.fedrc", None, steps)
    assert main(["merge", str(fed["a"]), str(at), "--base", str(fed["g0"]),
                 "--out", str(tmp_path / "g1.fedrc")]) == 0
    merged = counters(tmp_path / "g1.fedrc")
    assert set(merged.values()) == {steps}  # the maximum of the edges' counters
    over = forged(fed["b"], tmp_path / "over.fedrc", None, steps + 1)
    assert main(["merge", str(fed["a"]), str(over), "--base", str(fed["g0"]),
                 "--out", str(tmp_path / "g2.fedrc")]) == 3


def test_an_edge_whose_vehicles_report_no_steps_has_its_counters_taken_as_the_bases(
        fed: dict[str, Path], tmp_path: Path) -> None:
    """`steps` is optional for other writers (formats/checkpoint.md §3; a Flower-run edge
    has none): its file is accepted, and its counters, unbounded by anything it reports,
    count as the base's in the maximum."""
    head = _head(fed["b"])
    kids = head["children"]
    assert isinstance(kids, list)
    for c in kids:
        c.pop("steps")
    tensors = safetensors.torch.load_file(str(fed["b"]))
    for k in tensors:
        if k.endswith("num_batches_tracked"):
            tensors[k] = torch.tensor(2 ** 62, dtype=tensors[k].dtype)
    quiet = tmp_path / "b.fedrc"
    write_checkpoint(quiet, head, tensors, force=True)
    assert main(["merge", str(fed["a"]), str(quiet), "--base", str(fed["g0"]),
                 "--out", str(tmp_path / "g1.fedrc")]) == 0
    assert counters(tmp_path / "g1.fedrc") == counters(fed["a"])  # a's, the only reported
