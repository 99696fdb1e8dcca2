"""An edge of a large fleet can honestly list 250,000 vehicles: its header (about 40 MB) is
read, checked and merged (it hung `inspect`, `merge` and `evaluate` for minutes), and the
work bounds on a header are parameters that refuse beyond them with one line."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.errors import FedrcError
from fedrc_edge.formats.checkpoint import HeaderLimits, open_checkpoint, read_header

from .helpers import many_vehicles_edge

N = 250_000


def _quiet(argv: list[str]) -> int:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return main(argv)


def test_a_250000_vehicle_edge_is_read_checked_and_merged(tmp_path: Path,
                                                          example_logs: Path) -> None:
    edge = many_vehicles_edge(tmp_path / "e.fedrc", N)
    assert _quiet(["inspect", str(edge)]) == 0
    g1 = tmp_path / "g1.fedrc"
    assert _quiet(["merge", str(edge), "--out", str(g1)]) == 0
    kid = read_header(g1).to_json()["children"][0]
    means = [100.0 + (i % 7) for i in range(N)]  # what the builder wrote, pooled by hand
    assert kid["n"] == N and kid["mean"] == pytest.approx(math.fsum(means) / N, rel=1e-15)
    assert _quiet(["evaluate", str(edge), str(example_logs / "test"), "--device", "cpu"]) == 0


def test_header_work_bounds_are_parameters(tmp_path: Path) -> None:
    edge = many_vehicles_edge(tmp_path / "e.fedrc", 50, files=True)
    with open_checkpoint(edge, HeaderLimits(max_children=50, max_files_per_child=1)):
        pass  # at the limits: accepted
    with pytest.raises(FedrcError, match="lists 50 children, over the limit of 49"):
        open_checkpoint(edge, HeaderLimits(max_children=49))
    with pytest.raises(FedrcError, match=r"header of \d+ bytes is over the limit of 1000"):
        open_checkpoint(edge, HeaderLimits(max_header_bytes=1000))
    with pytest.raises(ValueError, match="max_children must be a positive integer"):
        HeaderLimits(max_children=0)


def test_too_many_files_for_one_vehicle_is_one_line(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """The default bound (100,000 files a vehicle), through the command line: exit 3."""
    edge = many_vehicles_edge(tmp_path / "e.fedrc", 1, files=True)
    import safetensors
    import safetensors.torch

    with safetensors.safe_open(str(edge), "pt") as f:
        header = json.loads(f.metadata()["fedrc"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    header["children"][0]["files"] *= 100_001
    safetensors.torch.save_file(tensors, str(edge), metadata={"fedrc": json.dumps(header)})
    capsys.readouterr()
    assert main(["inspect", str(edge)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {edge}: children[0].files lists 100001 files, over the limit of "
                   "100000"], err
