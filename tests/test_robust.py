"""Robust rules and the screen against edges that lie together, with independent
expectations.

- Flower's own ``aggregate_median``, ``aggregate_trimmed_avg`` and ``aggregate_krum`` as
  oracles where they apply (uniform weights; Multi-Krum with proportion weights);
- numpy re-implementations from the papers for the weighted forms and for clipping (Yin et
  al. 2018: coordinate-wise median and trimmed mean; Blanchard et al. 2017: Krum; Sun et
  al. 2019: norm thresholding);
- attack cases through the real ``merge`` on checkpoint files (and one through ``ingest``),
  each saying which rule holds and which does not, and asserting both. "Holds": the global's
  parameters stay within half an honest update of the honest edges' mean update.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.edge.edge_round import IngestOptions, ingest
from fedrc_edge.edge.training import TrainConfig, TrainResult
from fedrc_edge.errors import ClaimError, FedrcError
from fedrc_edge.files.atomic import sha256_file
from fedrc_edge.formats.checkpoint import load_all, write_checkpoint
from fedrc_edge.formats.header import Header
from fedrc_edge.strategies import is_parameter
from fedrc_edge.strategies.ordering import Ranks
from fedrc_edge.strategies.robust import (
    Clip,
    MultiKrum,
    SetMeasures,
    TrimmedMean,
    make_robust,
    weighted_median,
)

from .helpers import header
from .test_strategies import _random_model

RNG = np.random.default_rng(11)


@pytest.fixture
def flower() -> types.SimpleNamespace:
    pytest.importorskip("flwr", reason="Flower is a test dependency (scripts/setup.sh --test)")
    from flwr.server.strategy.aggregate import (
        aggregate_krum,
        aggregate_median,
        aggregate_trimmed_avg,
    )

    return types.SimpleNamespace(median=aggregate_median, trimmed=aggregate_trimmed_avg,
                                 krum=aggregate_krum)


# -- the rules against Flower's code and against the papers, on arrays -----------------------
def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))


@pytest.mark.parametrize("n", [4, 5])
def test_median_with_uniform_weights_is_flowers(flower: types.SimpleNamespace, n: int) -> None:
    kids = [RNG.normal(size=(50,)) for _ in range(n)]
    theirs = flower.median([([k], 1) for k in kids])[0]
    ours = weighted_median(_t(np.stack(kids)), torch.full((n,), 1.0 / n, dtype=torch.float64))
    np.testing.assert_allclose(ours.numpy(), theirs, rtol=1e-15, atol=1e-15)


def test_trimmed_mean_with_uniform_weights_is_flowers(flower: types.SimpleNamespace) -> None:
    kids = [RNG.normal(size=(40,)) for _ in range(8)]
    theirs = flower.trimmed([([k], 1) for k in kids], 0.25)[0]  # cuts int(0.25 * 8) = 2
    ours = TrimmedMean(0.25).center(_t(np.stack(kids)), torch.full((8,), 0.125,
                                                                     dtype=torch.float64))
    np.testing.assert_allclose(ours.numpy(), theirs, rtol=1e-13, atol=1e-15)


def test_multi_krum_with_proportion_weights_is_flowers(flower: types.SimpleNamespace) -> None:
    n, f, m = 7, 2, 3
    kids = [RNG.normal(size=(30,)) for _ in range(n)]
    kids[1] += 5.0
    kids[4] -= 3.0
    examples = [10, 20, 30, 40, 50, 60, 70]
    theirs = flower.krum([([k], e) for k, e in zip(kids, examples, strict=True)], f, m)[0]
    measures = SetMeasures(n, distances=True)
    measures.add("parameters", [_t(k) for k in kids], None)
    plan = MultiKrum(f, m).plan(measures, [e / sum(examples) for e in examples],
                                [str(i) for i in range(n)])
    ours = sum(w * k for w, k in zip(plan.weights, kids, strict=True))
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12)
    assert 1 not in (plan.kept or []) and 4 not in (plan.kept or [])


def _weighted_median_numpy(values: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per column: sort, and take the first value whose cumulative weight reaches half the
    total (the mean with the next one on an exact tie)."""
    out = np.empty(values.shape[1])
    for j in range(values.shape[1]):
        order = np.argsort(values[:, j], kind="stable")
        v, c = values[order, j], np.cumsum(w[order])
        i = int(np.searchsorted(c, w.sum() / 2 - 1e-12))
        out[j] = (v[i] + v[i + 1]) / 2 if abs(c[i] - w.sum() / 2) < 1e-12 else v[i]
    return out


def _trimmed_numpy(values: np.ndarray, w: np.ndarray, beta: float) -> np.ndarray:
    """Per column: drop floor(beta n) values at each end by count, weighted mean of the rest."""
    k = int(beta * values.shape[0])
    out = np.empty(values.shape[1])
    for j in range(values.shape[1]):
        order = np.argsort(values[:, j], kind="stable")[k:values.shape[0] - k]
        out[j] = (values[order, j] * w[order]).sum() / w[order].sum()
    return out


def test_weighted_median_and_trimmed_mean_by_their_definitions() -> None:
    values = RNG.normal(size=(5, 200))
    w = np.array([0.05, 0.4, 0.1, 0.3, 0.15])
    ours = weighted_median(_t(values), _t(w)).numpy()
    np.testing.assert_allclose(ours, _weighted_median_numpy(values, w), rtol=0, atol=0)
    tie = np.array([0.25, 0.25, 0.25, 0.25])  # an exact half: the mean of the middle two
    np.testing.assert_allclose(weighted_median(_t(values[:4]), _t(tie)).numpy(),
                               np.median(values[:4], axis=0), rtol=1e-15)
    ours = TrimmedMean(0.2).center(_t(values), _t(w)).numpy()
    np.testing.assert_allclose(ours, _trimmed_numpy(values, w, 0.2), rtol=1e-13)


def test_float32_median_and_trimmed_mean_with_ties_and_weightless_children() -> None:
    """The sorting network's path (float32, 8 children) by the definitions: values with
    many ties (so that the children's order within a tie decides the cumulative weight),
    children of weight 0, an exact half; blocks of columns end inside the piece."""
    from fedrc_edge.strategies.ordering import BLOCK

    values = RNG.integers(-2, 3, size=(8, BLOCK + 300)).astype(np.float32)
    for w in (np.array([0.0, 0.25, 0.0, 0.25, 0.1, 0.0, 0.3, 0.1]), np.full(8, 0.125),
              RNG.random(8)):
        ours = weighted_median(torch.from_numpy(values), _t(w)).numpy()
        np.testing.assert_array_equal(ours, _weighted_median_numpy(values.astype(float), w))
        ours = TrimmedMean(0.25).center(torch.from_numpy(values), _t(w)).numpy()
        np.testing.assert_allclose(ours, _trimmed_numpy(values.astype(float), w, 0.25),
                                   rtol=1e-13, atol=1e-15)


def test_clip_scales_updates_to_k_times_the_lower_median_norm() -> None:
    """Sun et al.'s norm thresholding with the bound K x the lower median of the norms."""
    start = RNG.normal(size=(100,))
    ups = [RNG.normal(size=(100,)) * s for s in (1.0, 2.0, 3.0, 50.0)]
    measures = SetMeasures(4)
    measures.add("parameters", [_t(start + u) for u in ups], _t(start))
    plan = Clip(1.5).plan(measures, [0.25] * 4, ["a", "b", "c", "d"])
    norms = [float(np.linalg.norm(u)) for u in ups]
    bound = 1.5 * sorted(norms)[1]  # the lower median of four
    for i, u in enumerate(ups):
        got = plan.value("parameters", i, _t(start + u), _t(start)).numpy() - start
        np.testing.assert_allclose(got, u * min(1.0, bound / norms[i]), rtol=1e-12)


# -- attack cases through merge ----------------------------------------------------------
def _update(seed: int) -> dict[str, torch.Tensor]:
    """An honest edge's update in every float tensor (buffers too): a direction the honest
    edges share (norm 0.01 an element) and a fifth of that of its own."""
    common, own = torch.Generator().manual_seed(99), torch.Generator().manual_seed(100 + seed)
    out = {k: (torch.randn(t.shape, generator=common) + 0.2 * torch.randn(t.shape,
                                                                        generator=own)) * 0.01
           for k, t in _random_model(0).items() if t.is_floating_point()}
    return {k: v.abs() if k.endswith("running_var") else v for k, v in out.items()}


def _params_times(u: dict[str, torch.Tensor], factor: float) -> dict[str, torch.Tensor]:
    """The update with its parameters (not its BatchNorm statistics) times ``factor``."""
    return {k: v * factor if is_parameter(k, True) else v for k, v in u.items()}


def _fleet(tmp: Path, n: int, attack: Callable[[int, dict[str, torch.Tensor]],
                                                dict[str, torch.Tensor]] | None = None,
           claims: Callable[[int], dict[str, Any]] | None = None,
           weighting: str = "proportion") -> tuple[Path, list[Path], dict[str, torch.Tensor]]:
    """A base and ``n`` edges (n_i = 10 (i + 1)); ``attack(i, update)`` gives edge i's
    update (None: honest). Returns the base, the edges, and the honest edges' mean update."""
    tmp.mkdir(parents=True, exist_ok=True)
    base_t = _random_model(0)
    strategy = {"name": "fedavg", "weighting": weighting}
    bh = header(kind="global", ident="cloud", strategy="fedavg", weighting=weighting)
    bh.update(round=0, base=None, stats=None, children=[], strategy=strategy)
    base = tmp / "g0.fedrc"
    write_checkpoint(base, bh, base_t, force=True)
    edges, honest = [], []
    for i in range(n):
        u = _update(i)
        bad = attack(i, u) if attack is not None else None
        if bad is None:
            honest.append(u)
        t = {k: (v + (bad or u)[k]) if k in u else v for k, v in base_t.items()}
        kw = {"n": 10 * (i + 1), "mean": 90.0 + 3 * i, "var": 20.0, **(claims(i) if claims
                                                                       else {})}
        h = header(ident=f"e{i}", strategy="fedavg", weighting=weighting,
                   base_sha=sha256_file(base), **kw)
        h["strategy"] = strategy
        h["base"]["round"] = 0
        edges.append(tmp / f"e{i}.fedrc")
        write_checkpoint(edges[-1], h, t, force=True)
    mean = {k: sum(u[k] for u in honest) / len(honest) if honest else torch.zeros_like(v)
            for k, v in _update(0).items()}
    return base, edges, mean


def _error(out: Path, base: Path, honest: dict[str, torch.Tensor],
           group: Callable[[str], bool] = lambda k: is_parameter(k, True)) -> float:
    """|global - base - honest mean update| / |honest mean update|, over a group of tensors."""
    _, g = load_all(out)
    _, b = load_all(base)
    keys = [k for k in honest if group(k)]
    num = sum(float(((g[k].double() - b[k].double()) - honest[k].double()).square().sum())
              for k in keys)
    den = sum(float(honest[k].double().square().sum()) for k in keys)
    return (num / den) ** 0.5


OFF = 1e9  # a screen that lets everything through: the rule alone decides


def _merged(base: Path, edges: list[Path], out: Path, rule: str | None = None,
            screen: float = OFF, floor: float | None = None, **params: Any) -> Header:
    extra = {} if floor is None else {"min_update_scale": floor}
    return merge(edges, out, MergeOptions(base_path=base, max_update_ratio=screen, force=True,
                                          robust=make_robust(rule, params), **extra)).header


def _scaled(f: int, factor: float) -> Callable[[int, dict[str, torch.Tensor]],
                                              dict[str, torch.Tensor] | None]:
    """The first ``f`` edges send ``factor`` times their update."""
    return lambda i, u: _params_times(u, factor) if i < f else None


def test_two_colluders_of_five_held_by_every_rule_and_the_screen(tmp_path: Path) -> None:
    """f = 2 < n/2 edges x1000: the plain mean fails; median, trimmed mean (beta 0.4 cuts
    2), clip and the screen hold (the lower median of all five norms is honest)."""
    base, edges, honest = _fleet(tmp_path, 5, _scaled(2, 1000.0))
    out = tmp_path / "g1.fedrc"
    _merged(base, edges, out)
    assert _error(out, base, honest) > 100
    for rule, params in (("median", {}), ("trimmed-mean", {"trim_beta": 0.4}),
                         ("clip", {"clip_factor": 2.0})):
        _merged(base, edges, out, rule, **params)
        assert _error(out, base, honest) < 0.5, rule
    with pytest.raises(FedrcError, match="lower median"):
        _merged(base, edges, out, screen=10.0)
    rec = merge(edges, out, MergeOptions(base_path=base, drop_outliers=True, force=True)
                ).header.screening
    assert rec is not None and rec.dropped == ("e0", "e1")
    assert _error(out, base, honest) < 0.5


def test_multi_krum_holds_two_of_seven(tmp_path: Path) -> None:
    """n = 7 > 2f + 2 = 6: Multi-Krum keeps honest edges only; with f = 2 of 5 (no
    guarantee) it still runs, and says so."""
    base, edges, honest = _fleet(tmp_path / "seven", 7, _scaled(2, 1000.0))
    out = tmp_path / "g1.fedrc"
    h = _merged(base, edges, out, "multi-krum", krum_f=2)
    assert h.screening is not None and h.screening.robust is not None
    assert sorted(h.screening.robust["kept"]) == ["e2", "e3", "e4", "e5", "e6"]  # type: ignore[arg-type]
    assert _error(out, base, honest) < 0.5
    base, edges, _ = _fleet(tmp_path / "five", 5, _scaled(2, 1000.0))
    res = merge(edges, out, MergeOptions(base_path=base, max_update_ratio=OFF, force=True,
                                         robust=make_robust("multi-krum", {"krum_f": 2})))
    assert any("needs n > 2f + 2" in w for w in res.warnings)


def test_a_colluding_majority_holds_against_nothing(tmp_path: Path) -> None:
    """Two x1000 of three: the screen's yardstick is a colluder's (exit 0, no outlier) and
    every rule follows the majority. No rule holds; the docs say so."""
    base, edges, honest = _fleet(tmp_path, 3, _scaled(2, 1000.0))
    out = tmp_path / "g1.fedrc"
    h = _merged(base, edges, out, screen=10.0)
    assert h.screening is not None and h.screening.outliers == ()
    for rule in ("median", "trimmed-mean", "clip"):
        _merged(base, edges, out, rule)
        assert _error(out, base, honest) > 100, rule


def test_zero_update_sybils_are_a_majority_the_floor_trades_against(tmp_path: Path) -> None:
    """Two edges with zero update and one honest: a majority of sybils, past the one
    hostile participant the screen is built for. At the default floor (0.1% of the base's
    norm, under the honest edges' scale: formats/checkpoint.md §8) the honest edge is
    refused as an outlier, named, and the round does not move the model: a stall, as a
    majority of sybils stalls the median. An operator who raises the floor (1%, the old
    default, which let a 10.1x reversed update pass beside one honest edge) keeps the
    honest edge in: the plain mean moves by its weight (1/6 here)."""
    base, edges, honest = _fleet(tmp_path, 3, lambda i, u: {k: v * 0 for k, v in u.items()}
                                 if i >= 1 else None)
    out = tmp_path / "g1.fedrc"
    with pytest.raises(ClaimError, match=r"e0\.fedrc: update: norm .* the lower median"):
        _merged(base, edges, out, screen=10.0)
    h = merge(edges, out, MergeOptions(base_path=base, max_update_ratio=10.0, force=True,
                                       drop_outliers=True)).header
    assert h.screening is not None and h.screening.outliers == ("e0",)
    assert _error(out, base, honest) == pytest.approx(1.0, rel=1e-6)  # did not move
    h = _merged(base, edges, out, screen=10.0, floor=0.01)
    assert h.screening is not None and h.screening.outliers == ()
    assert _error(out, base, honest) == pytest.approx(5 / 6, rel=1e-5)  # 1/6 of the update
    _merged(base, edges, out, "median", screen=10.0, floor=0.01)
    assert _error(out, base, honest) == pytest.approx(1.0, rel=1e-6)  # did not move


def test_a_reversed_edge_just_under_the_limit(tmp_path: Path) -> None:
    """Edge e4 (weight 5/15) sends -9.9 x its update: under the screen's limit of 10, so it
    passes and pulls the plain mean far; clip bounds it to 2 x the lower median norm and
    median ignores it."""
    base, edges, honest = _fleet(tmp_path, 5, lambda i, u: _params_times(u, -9.9)
                                 if i == 4 else None)
    out = tmp_path / "g1.fedrc"
    h = _merged(base, edges, out, screen=10.0)
    assert h.screening is not None and h.screening.outliers == ()
    plain = _error(out, base, honest)
    assert plain > 3
    _merged(base, edges, out, "clip", screen=10.0, clip_factor=2.0)
    clipped = _error(out, base, honest)
    assert clipped < plain / 2.5
    _merged(base, edges, out, "median", screen=10.0)
    assert _error(out, base, honest) < 0.5


def test_poisoned_batchnorm_statistics_are_screened(tmp_path: Path) -> None:
    """An edge whose running means sit 3 away from the others' (values still plausible)
    and whose parameters are honest: the buffer screen refuses it by name; the median
    holds the global's running means to the honest ones."""
    def poison(i: int, u: dict[str, torch.Tensor]) -> dict[str, torch.Tensor] | None:
        if i != 0:
            return None
        return {k: v + 3.0 if k.endswith("running_mean") else v for k, v in u.items()}

    base, edges, honest = _fleet(tmp_path, 4, poison)
    out = tmp_path / "g1.fedrc"
    with pytest.raises(FedrcError, match="e0.fedrc: update of running_mean"):
        _merged(base, edges, out, screen=10.0)
    h = _merged(base, edges, out, "median", screen=OFF)
    assert h.screening is not None and h.screening.buffers is not None
    ratios = h.screening.buffers["running_mean"]["ratios"]  # type: ignore[index]
    assert ratios["e0"] > 100 > 2 > ratios["e1"]  # type: ignore[index, operator]
    assert _error(out, base, honest, lambda k: k.endswith("running_mean")) < 0.5
    _merged(base, edges, out)  # the plain mean follows the poison by e0's weight
    assert _error(out, base, honest, lambda k: k.endswith("running_mean")) > 10


def test_a_single_edge_is_never_screened_and_krum_refuses_it(tmp_path: Path) -> None:
    base, edges, _ = _fleet(tmp_path, 1, _scaled(1, 1000.0))
    out = tmp_path / "g1.fedrc"
    res = merge(edges, out, MergeOptions(base_path=base, force=True))
    assert any("one edge: its update is not screened" in w for w in res.warnings)
    _merged(base, edges, out, "median")
    _, g = load_all(out)
    _, e = load_all(edges[0])
    assert all(torch.equal(g[k], e[k]) for k in e)  # one child: every rule is that child
    with pytest.raises(FedrcError, match="needs at least f \\+ 3"):
        _merged(base, edges, out, "multi-krum")


def test_a_fabricated_heavy_edge_is_held_by_count_not_by_weight(tmp_path: Path) -> None:
    """e0 claims 10^6 frames of near-constant images (a consistent lie) and sends -9.9 x its
    update. With the plausibility rule off and an explicit cap of 0.5 it takes the cap's
    0.5 of the weight and passes the screen: the plain mean and the weighted median follow
    it; the trimmed mean cuts it by count. By default its n is held to the others' total
    (formats/strategies.md, "Plausible frame counts") and the plain mean holds too."""
    base, edges, honest = _fleet(
        tmp_path, 5, lambda i, u: _params_times(u, -9.9) if i == 0 else None,
        claims=lambda i: {"n": 10**6, "var": 0.01} if i == 0 else {}, weighting="fedrc")
    out = tmp_path / "g1.fedrc"

    def run(rule: str | None, **params: Any) -> float:
        merge(edges, out, MergeOptions(base_path=base, max_weight=0.5, force=True,
                                       robust=make_robust(rule, params), plausibility=None))
        return _error(out, base, honest)

    merge(edges, out, MergeOptions(base_path=base, force=True))
    assert _error(out, base, honest) < 0.6
    assert run(None) > 3
    assert run("trimmed-mean", trim_beta=0.2) < 0.6
    assert run("median") > 3


# -- at the edge: ingest over its vehicles -------------------------------------------------
class _Scripted:
    """An executor whose vehicles 'train' to start + a fixed update (vehicle 0: x1000)."""

    name = "local"

    def __init__(self) -> None:
        self.updates: list[dict[str, torch.Tensor]] = []

    def train(self, jobs: Sequence[Any], model: torch.nn.Module,
              on_step: Callable[[str], None] | None = None) -> Iterator[TrainResult]:
        for i, job in enumerate(jobs):
            u = {k: v for k, v in _params_times(_update(i), 1000.0 if i == 0 else 1.0).items()
                 if k in job.start}
            self.updates.append(u)
            state = {k: (v + u[k]) if k in u else v.clone() for k, v in job.start.items()}
            yield TrainResult(state, 1, 1.0)

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        return map(fn, items)

    def close(self) -> None:
        pass


def test_ingest_median_over_the_vehicles(tmp_path: Path, example_logs: Path, g0: Path) -> None:
    """Four vehicles (two cities' folders as one edge), one sending x1000: the edge's
    median holds, the plain weighted mean does not; the rule is in the edge's provenance."""
    logdirs = [example_logs / "city-a", example_logs / "city-b"]
    errors = {}
    for rule in (None, "median"):
        ex = _Scripted()
        out = tmp_path / f"edge-{rule}.fedrc"
        res = ingest(logdirs, g0, out, IngestOptions("edge", TrainConfig((32, 32),
                                                                          local_steps=1),
                                                     executor=ex, robust=make_robust(rule)))
        _, e = load_all(out)
        _, b = load_all(g0)
        honest = {k: sum(u[k] for u in ex.updates[1:]) / 3 for k in ex.updates[0]}
        keys = [k for k in honest if is_parameter(k, True)]
        num = sum(float((e[k].double() - b[k].double() - honest[k].double()).square().sum())
                  for k in keys)
        den = sum(float(honest[k].double().square().sum()) for k in keys)
        errors[rule] = (num / den) ** 0.5
        if rule is not None:
            assert res.header.provenance.config["robust"]["rule"] == "median"  # type: ignore[index]
    assert errors[None] > 100 and errors["median"] < 0.6


def test_clip_with_no_edge_over_its_bound_is_the_plain_merge(tmp_path: Path) -> None:
    """Clip runs in the merge's one pass; when no edge is over K x the lower median (K large
    here) nothing is redone and the global is the plain merge's, bit for bit."""
    base, edges, _ = _fleet(tmp_path, 4)
    _merged(base, edges, tmp_path / "plain.fedrc")
    h = _merged(base, edges, tmp_path / "clip.fedrc", "clip", clip_factor=50.0)
    _, plain = load_all(tmp_path / "plain.fedrc")
    _, clipped = load_all(tmp_path / "clip.fedrc")
    assert all(torch.equal(plain[k], clipped[k]) for k in plain)
    assert h.screening is not None and h.screening.robust is not None
    scales = h.screening.robust["scales"]
    assert all(x == 1.0 for g in scales.values() for x in g.values())  # type: ignore[union-attr]


def test_multi_krum_after_the_screen_left_an_edge_out(tmp_path: Path) -> None:
    """The screen drops the x1000 edge in Multi-Krum's first pass; Krum then chooses among
    the rest from the same measures: the global is the one Krum gives the six honest edges
    merged on their own."""
    base, edges, _ = _fleet(tmp_path, 7, _scaled(1, 1000.0))
    opts = {"base_path": base, "drop_outliers": True, "force": True,
            "robust": make_robust("multi-krum", {"krum_f": 1})}
    h = merge(edges, tmp_path / "all.fedrc", MergeOptions(**opts)).header
    assert h.screening is not None and h.screening.dropped == ("e0",)
    merge(edges[1:], tmp_path / "six.fedrc", MergeOptions(**opts))
    _, got = load_all(tmp_path / "all.fedrc")
    _, six = load_all(tmp_path / "six.fedrc")
    assert all(torch.equal(got[k], six[k]) for k in six)


def test_clip_after_the_screen_left_an_edge_out_reads_twice(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    """The screen drops the x1000 edge; clip then bounds the x3 edge from the aborted
    pass's norms of the four kept: two passes over the edges, not three, and the global
    the four merged on their own give."""
    from fedrc_edge.cloud import cloud_round

    base, edges, _ = _fleet(tmp_path, 5, lambda i, u: _params_times(u, 1000.0) if i == 0
                            else _params_times(u, 3.0) if i == 1 else None)
    passes = []
    stream = cloud_round.stream

    def counted(*args: Any) -> Any:
        passes.append(len(args[0]))
        return stream(*args)

    monkeypatch.setattr(cloud_round, "stream", counted)
    opts = {"base_path": base, "drop_outliers": True, "force": True,
            "robust": make_robust("clip", {"clip_factor": 1.5})}
    h = merge(edges, tmp_path / "all.fedrc", MergeOptions(**opts)).header
    assert passes == [5, 4]
    assert h.screening is not None and h.screening.dropped == ("e0",)
    assert h.screening.robust is not None
    scales = h.screening.robust["scales"]["parameters"]  # type: ignore[index]
    assert scales["e1"] < 1.0 and scales["e2"] == 1.0  # type: ignore[index]
    merge(edges[1:], tmp_path / "four.fedrc", MergeOptions(**opts))
    assert passes[2:] == [4, 4]  # alone: the optimistic pass, then the clipped one
    _, got = load_all(tmp_path / "all.fedrc")
    _, four = load_all(tmp_path / "four.fedrc")
    assert all(torch.equal(got[k], four[k]) for k in four)


def test_a_rule_is_checked_on_the_edges_the_screen_kept(tmp_path: Path) -> None:
    """Trimmed mean with beta 0.2 cuts one value of five, none of the four left once the
    screen drops the x1000 edge, and says so: the global is then the kept edges' mean."""
    base, edges, _ = _fleet(tmp_path, 5, _scaled(1, 1000.0))
    opts = {"base_path": base, "drop_outliers": True, "force": True}
    res = merge(edges, tmp_path / "trim.fedrc",
                MergeOptions(**opts, robust=make_robust("trimmed-mean", {"trim_beta": 0.2})))
    assert [w for w in res.warnings if "trims no value" in w] == [
        "trimmed-mean: beta 0.2 trims no value of 4 children (floor(beta n) = 0): it is the "
        "weighted mean"]
    merge(edges, tmp_path / "mean.fedrc", MergeOptions(**opts))
    _, trimmed = load_all(tmp_path / "trim.fedrc")
    _, mean = load_all(tmp_path / "mean.fedrc")
    assert all(torch.allclose(trimmed[k].double(), mean[k].double(), rtol=1e-6, atol=1e-7)
               for k in mean if mean[k].is_floating_point())


def _recorded(r: Ranks, seen: list[tuple[np.ndarray, np.ndarray]], rank: torch.Tensor
              ) -> np.ndarray:
    """A rule that keeps each block's ranks and picks each column's value at ``rank``."""
    a = sum(x.shape[1] for x, _ in seen)
    seen.append((r.values().copy(), r.children().copy()))
    return r.pick(rank[a:a + seen[-1][0].shape[1]].numpy())


def test_columns_are_ordered_as_a_stable_sort_orders_them() -> None:
    """``ordering.column_map`` (a sorting network over int64 keys, in blocks of columns)
    against ``torch.sort(stable=True)``: the same values and the same children, ties (and
    -0 against +0) in the children's order, for every number of children up to 40 and for
    float32, float16 and bfloat16 pieces; float64 and very many children take torch.sort
    itself. Each case runs with fresh arrays and with one ``Scratch`` lent to every case in
    turn (as a merge lends its workspace's), of other sizes before it."""
    from fedrc_edge.strategies.ordering import Scratch, column_map

    torch.manual_seed(3)
    lent = Scratch()
    cases = [(n, torch.float32) for n in range(1, 41)] + [
        (7, torch.float16), (8, torch.bfloat16), (300, torch.float32), (7, torch.float64)]
    for n, dtype in cases:
        v = torch.randn(n, 2000).to(dtype)
        v[:, :200] = v[0, :200].clone()  # every child equal
        v[:, 200:300] = torch.tensor([1.0, -1.0] * n, dtype=dtype)[:n, None]
        v[:, 300:400] = 0.0
        v[n // 2, 300:400] = -0.0
        v[0, 400:410] = torch.tensor([3.4e38, -3.4e38] * 5, dtype=torch.float32).to(dtype)
        v[:, 410:420] = torch.randint(0, 3, (n, 10)).to(dtype)  # many ties, in any order
        rank = torch.randint(0, n, (2000,))
        want = torch.sort(v.double(), dim=0, stable=True)
        for scratch in (None, lent):
            seen: list[tuple[np.ndarray, np.ndarray]] = []
            picked = column_map(v, functools.partial(_recorded, seen=seen, rank=rank),
                                block=512, scratch=scratch)
            assert [x.shape[1] for x, _ in seen] == [512, 512, 512, 464]
            got = torch.from_numpy(np.concatenate([x for x, _ in seen], axis=1))
            idx = torch.from_numpy(np.concatenate([c for _, c in seen], axis=1))
            assert torch.equal(got, want.values), (n, dtype)
            assert torch.equal(idx, want.indices), (n, dtype)
            assert got.dtype == torch.float64 and idx.dtype == torch.int64
            assert torch.equal(torch.from_numpy(picked), want.values.gather(0, rank[None])[0])
            assert not torch.signbit(got[got == 0]).any(), (n, dtype)  # -0 is +0
