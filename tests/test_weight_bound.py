"""Issue 34, item 6: what self-reported statistics can buy is bounded. `fedrc init`'s
default strategy holds any one child's weight to 0.5 at both tiers; the headers keep each
child's weight before the bound, and `inspect` shows both. Expectations by hand: the bound
found by bisection (another method than the water-filling), the merged values from the
edges' constant tensors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fedrc_edge.cli import main
from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.formats.checkpoint import read_header, write_checkpoint
from fedrc_edge.maths.stats import Gaussian
from fedrc_edge.maths.weights import child_weights
from fedrc_edge.strategies import make_strategy
from fedrc_edge.vehicle_logs.writer import LabelledFrame, write_vehicle_log

from .helpers import header, model_tensors
from .logs import frames


def _capped_by_bisection(w: np.ndarray, cap: float) -> np.ndarray:
    """min(cap, c w_k) with the c that makes the weights sum to 1."""
    lo, hi = 0.0, 1.0
    while np.minimum(cap, hi * w).sum() < 1.0 - 1e-15 and hi < 1e300:
        hi *= 2
    for _ in range(400):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if np.minimum(cap, mid * w).sum() < 1.0 else (lo, mid)
    return np.minimum(cap, hi * w)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 10_000), st.floats(0.0, 255.0),
                          st.floats(0.5, 4000.0)), min_size=1, max_size=8),
       st.floats(0.05, 1.0))
def test_the_bound_by_value(children: list[tuple[int, float, float]], cap: float) -> None:
    cw = child_weights([Gaussian(n, m, v) for n, m, v in children])
    s = make_strategy("fedrc", None, {"max_weight": cap})
    got = np.array(s.weights(cw, 1))
    held = max(cap, 1 / len(children))
    want = _capped_by_bisection(np.array(cw.fedrc), held)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert got.max() <= held + 1e-12 and math.isclose(got.sum(), 1.0, rel_tol=1e-12)
    assert make_strategy("fedrc").weights(cw, 1) == cw.fedrc  # no bound: the paper's


def test_init_writes_a_bound_only_when_given(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 45: no default bound (the paper's weights); `--max-weight W` adds one."""
    a, b = tmp_path / "a.fedrc", tmp_path / "b.fedrc"
    base = ["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
            "--input-size", "24x32"]
    assert main([*base, "--out", str(a)]) == 0
    assert main([*base, "--out", str(b), "--max-weight", "0.5"]) == 0
    assert read_header(a).strategy.to_json() == {"name": "fedrc", "weighting": "fedrc"}
    assert read_header(b).strategy.to_json()["max_weight"] == 0.5
    assert main([*base, "--out", str(tmp_path / "c.fedrc"), "--max-weight", "0"]) == 2
    capsys.readouterr()
    assert main(["strategies", "--json"]) == 0  # where a user finds it
    bound = json.loads(capsys.readouterr().out)["bound"]
    assert bound["name"] == "max_weight" and bound["init_default"] is None


def test_a_heavy_vehicle_is_held_to_the_bound_at_its_edge(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One vehicle with 24 frames beside two of 2: the proportions and FedRC's weights both
    give it most of the edge; a bound of 0.5 given at init holds it there."""
    logs = tmp_path / "logs"
    for i, (vid, n) in enumerate((("big", 24), ("small-1", 2), ("small-2", 2))):
        (logs / vid).mkdir(parents=True)
        write_vehicle_log(logs / vid / "drive.mcap",
                          [LabelledFrame(s, img, m) for s, img, m in frames(n, seed=i)],
                          vid, "camvid11")
    g0, e = tmp_path / "g0.fedrc", tmp_path / "e.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "24x32", "--max-weight", "0.5", "--out", str(g0)]) == 0
    assert main(["ingest", str(logs), "--base", str(g0), "--edge-id", "city",
                 "--local-steps", "1", "--batch-size", "2", "--out", str(e)]) == 0
    kids = {c.id: c for c in read_header(e).children}
    before = np.array([kids[v].uncapped_weight for v in ("big", "small-1", "small-2")])
    d = np.array([kids[v].distance for v in ("big", "small-1", "small-2")])
    np.testing.assert_allclose(before, (1 / d) / (1 / d).sum(), rtol=1e-12)  # Eq. 15
    assert before[0] > 0.5
    assert kids["big"].weight == 0.5
    for v, w in zip(("small-1", "small-2"), before[1:], strict=True):
        assert kids[v].weight == pytest.approx(0.5 * w / before[1:].sum(), rel=1e-12)
    capsys.readouterr()
    assert main(["inspect", str(e)]) == 0
    text = capsys.readouterr().out
    assert "bound     no child above weight 0.5" in text
    assert f"weight=0.5000 (before {before[0]:.4f})" in text


def test_a_fabricated_heavy_edge_is_held_to_the_bound_at_the_cloud(tmp_path: Path) -> None:
    """An edge that claims 10^6 frames with its parent's Gaussian takes all but all of
    FedRC's weight, and all of the proportions'; under a bound of 0.5 (given at init; the
    plausibility rule off, so that the bound alone is what holds it: with two peers of 40
    frames it would hold its n to 80, tests/test_plausible_n.py) it takes 0.5, and the
    merged model shows it."""
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "24x32", "--max-weight", "0.5", "--out", str(g0)]) == 0
    strategy = read_header(g0).strategy.to_json()
    edges = []
    for ident, scale, n, mean, var in (("liar", 9.0, 1_000_000, 100.0, 50.0 / 1_000_000),
                                       ("a", 1.0, 40, 80.0, 2.0), ("b", 2.0, 40, 120.0, 2.0)):
        h = header(ident=ident, n=n, mean=mean, var=var)
        h["strategy"] = strategy  # the federation's record, as every edge copies it
        write_checkpoint(tmp_path / f"{ident}.fedrc", h, model_tensors(scale), force=True)
        edges.append(tmp_path / f"{ident}.fedrc")
    out = merge(edges, tmp_path / "g1.fedrc", MergeOptions(plausibility=None))
    kids = {c.id: c for c in out.header.children}
    assert kids["liar"].uncapped_weight is not None and kids["liar"].uncapped_weight > 0.999
    assert kids["liar"].weight == 0.5
    wa, wb = kids["a"].weight, kids["b"].weight
    assert wa + wb == pytest.approx(0.5, rel=1e-12)
    ua, ub = kids["a"].uncapped_weight, kids["b"].uncapped_weight
    assert ua is not None and ub is not None and wa / wb == pytest.approx(ua / ub, rel=1e-9)
    merged = safetensors.torch.load_file(str(out.path))
    key = next(k for k, t in merged.items() if t.is_floating_point()
               and not k.endswith("running_var"))
    want = 0.5 * 9.0 + wa * 1.0 + wb * 2.0
    assert torch.allclose(merged[key], torch.full_like(merged[key], want), rtol=1e-6)
