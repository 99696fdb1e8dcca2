"""A default that keeps the method (issue 45, item 3): no default bound on any weight (the
paper's weights on honest inputs, at both tiers and at any node of two children), and at
the cloud an edge's self-reported n held to what its peers and its history make plausible.

Expectations come from a re-implementation of the paper's Eqs. 8-9, 14 and 15 here, and
from the same merge with the plausibility rule off (the weighting's weights as they are).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import safetensors

from fedrc_edge.cli import main
from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.formats.checkpoint import read_header
from fedrc_edge.maths.plausibility import Plausibility, cap_each

from .helpers import model_tensors, write_edge

# CamVid's four cities as the table's edges hold them (n, mean, var of the paper's Eq. 6-7)
CITIES = [("0001TP", 106, 98.2, 0.61), ("0006R0", 87, 104.9, 0.83),
          ("0016E5", 261, 101.3, 0.12), ("Seq05VD", 146, 96.0, 0.35)]


def paper_fedrc(children: list[tuple[int, float, float]]) -> list[float]:
    """Eqs. 8-9 (the parent), 14 (Bhattacharyya distance) and 15 (inverse distance)."""
    n = sum(c[0] for c in children)
    mu = sum(c[0] * c[1] for c in children) / n
    var = sum((c[0] / n) ** 2 * c[2] for c in children)
    d = [0.25 * (m - mu) ** 2 / (v + var) + 0.5 * math.log((v + var) / (2 * math.sqrt(v * var)))
         for _, m, v in children]
    inv = [1 / x for x in d]
    return [x / sum(inv) for x in inv]


def _edges(tmp_path: Path, cities: list[tuple[str, int, float, float]], round_: int = 1,
           base_sha: str = "0" * 64, strategy: str = "fedrc") -> list[Path]:
    return [write_edge(tmp_path / f"{c}-r{round_}.fedrc", model_tensors(1.0 + 0.01 * i),
                       ident=c, n=n, mean=m, var=v, round_=round_, base_sha=base_sha,
                       strategy=strategy, weighting="proportion" if strategy == "fedavg"
                       else "fedrc")
            for i, (c, n, m, v) in enumerate(cities)]


def _weights(path: Path) -> dict[str, float]:
    return {c.id: c.weight for c in read_header(path).children}


def test_honest_cloud_weights_are_the_papers_bit_for_bit(tmp_path: Path) -> None:
    edges = _edges(tmp_path, CITIES)
    merge(edges, tmp_path / "g.fedrc", MergeOptions())
    merge(edges, tmp_path / "off.fedrc", MergeOptions(plausibility=None))
    got, off = _weights(tmp_path / "g.fedrc"), _weights(tmp_path / "off.fedrc")
    assert got == off  # bit for bit: nothing held
    ours = paper_fedrc([(n, m, v) for _, n, m, v in CITIES])
    assert [got[c[0]] for c in CITIES] == pytest.approx(ours, rel=1e-12, abs=0)
    assert max(got.values()) > 0.5  # the paper's weights, though one edge takes most
    h = read_header(tmp_path / "g.fedrc")
    assert h.screening is not None and h.screening.held is None
    assert all(c.uncapped_weight is None for c in h.children)


def test_init_writes_no_bound_and_two_children_keep_their_proportions(
        tmp_path: Path, example_logs: Path) -> None:
    """Tried as a new user would: `fedrc init --strategy fedavg`, an ingest of an edge of two
    vehicles, a merge of two edges: every weight is n_k / sum n (issue 45: 0.5 and 0.5 with
    the old default bound)."""
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--strategy", "fedavg", "--out", str(g0)]) == 0
    assert "max_weight" not in read_header(g0).strategy.to_json()
    e = tmp_path / "e.fedrc"
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--local-steps", "1", "--out", str(e)]) == 0
    kids = read_header(e).children
    assert len(kids) == 2
    total = sum(c.n for c in kids)
    assert [c.weight for c in kids] == [c.n / total for c in kids]
    two = _edges(tmp_path, [("big", 600, 100.0, 0.5), ("small", 400, 101.0, 0.6)],
                 strategy="fedavg")
    merge(two, tmp_path / "g.fedrc", MergeOptions())
    assert _weights(tmp_path / "g.fedrc") == {"big": 0.6, "small": 0.4}


def test_the_edge_tier_keeps_fedrcs_weights(tmp_path: Path, example_logs: Path) -> None:
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    e = tmp_path / "e.fedrc"
    assert main(["ingest", str(example_logs / "city-b"), "--base", str(g0), "--edge-id", "b",
                 "--local-steps", "1", "--out", str(e)]) == 0
    kids = read_header(e).children
    ours = paper_fedrc([(c.n, c.mean, c.var) for c in kids])
    assert [c.weight for c in kids] == pytest.approx(ours, rel=1e-12, abs=0)
    assert all(c.uncapped_weight is None for c in kids)


def test_a_fabricated_heavy_edge_takes_at_most_half_by_default(tmp_path: Path) -> None:
    """n = 10^6 with a Gaussian consistent with its one vehicle, next to the parent's: held
    to the others' total (340 frames), its weight at most 340/680."""
    cities = CITIES[:3] + [("liar", 10 ** 6, 100.4, 0.01)]
    edges = _edges(tmp_path, cities)
    merge(edges, tmp_path / "off.fedrc", MergeOptions(plausibility=None))
    assert _weights(tmp_path / "off.fedrc")["liar"] > 0.99  # what it bought before
    merge(edges, tmp_path / "g.fedrc", MergeOptions())
    w = _weights(tmp_path / "g.fedrc")
    others = 106 + 87 + 261
    assert w["liar"] <= others / (2 * others) + 1e-15
    assert math.fsum(w.values()) == pytest.approx(1.0, abs=1e-15)
    h = read_header(tmp_path / "g.fedrc")
    assert h.screening is not None and h.screening.held is not None
    assert dict(h.screening.held) == {"liar": {
        "n": 10 ** 6, "plausible_n": others,
        "why": f"more frames than all the other edges together ({others})"}}
    liar = next(c for c in h.children if c.id == "liar")
    assert liar.n == 10 ** 6 and liar.uncapped_weight is not None
    res = main(["inspect", str(tmp_path / "g.fedrc")])
    assert res == 0


def test_a_hundredfold_jump_is_held_to_its_plausible_share(tmp_path: Path) -> None:
    """Round 1 honest; in round 2 edge A reports 100x its frames. With two edges (no peer
    rule) it is held to 10x (the default growth); with four, to the lower of that and the
    others' total. Its weight is at most its share of the plausible frames; the record
    says so. The others are not held (their n is their own history's)."""
    import hashlib

    for cities, plausible, why in (
            ([("A", 87, 104.9, 0.83), ("B", 146, 96.0, 0.35)], 870,
             "over 10x the 87 frames it reported the round before"),
            ([("A", 87, 104.9, 0.83), *[c for c in CITIES if c[0] != "0006R0"]], 513,
             "more frames than all the other edges together (513)")):
        g1 = tmp_path / f"g1-{len(cities)}.fedrc"
        merge(_edges(tmp_path, cities), g1, MergeOptions())
        sha = hashlib.sha256(g1.read_bytes()).hexdigest()
        jumped = [(c, n * (100 if c == "A" else 1), m, v) for c, n, m, v in cities]
        edges = _edges(tmp_path, jumped, round_=2, base_sha=sha)
        g2 = merge(edges, tmp_path / f"g2-{len(cities)}.fedrc",
                   MergeOptions(base_path=g1, max_update_ratio=1e9))
        assert g2.header.screening is not None
        held = dict(g2.header.screening.held or {})
        assert held == {"A": {"n": 8700, "plausible_n": plausible, "why": why}}
        w = {c.id: c.weight for c in g2.header.children}
        share = plausible / (plausible + sum(n for c, n, _, _ in cities if c != "A"))
        assert w["A"] <= share + 1e-15
        with safetensors.safe_open(str(tmp_path / f"g2-{len(cities)}.fedrc"), "pt") as f:
            assert "held" in json.loads(f.metadata()["fedrc"])["screening"]


def test_max_weight_stays_an_explicit_cap(tmp_path: Path) -> None:
    edges = _edges(tmp_path, CITIES)
    merge(edges, tmp_path / "g.fedrc", MergeOptions(max_weight=0.4))
    w = _weights(tmp_path / "g.fedrc")
    assert max(w.values()) == pytest.approx(0.4, abs=1e-15)


def test_inspect_names_the_hold(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    edges = _edges(tmp_path, CITIES[:3] + [("liar", 10 ** 6, 100.4, 0.01)])
    merge(edges, tmp_path / "g.fedrc", MergeOptions())
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "g.fedrc")]) == 0
    out = capsys.readouterr().out
    assert "held      liar: n=1000000 weighed as 454 (more frames than all the other " \
           "edges together (454)); its weight at most that share" in out


def test_the_rule_by_hand() -> None:
    rule = Plausibility()
    assert rule.holds([100, 100], [None, None]) == [None, None]  # two: no peer rule
    assert rule.holds([10 ** 6, 100], [None, None]) == [None, None]
    held = rule.holds([500, 100, 100, 100], [None, None, None, None])
    assert [h.plausible if h else None for h in held] == [300, None, None, None]
    assert rule.holds([300, 100, 100, 100], [None] * 4) == [None] * 4  # at the limit
    assert rule.holds([1001, 100], [100, 100])[0].plausible == 1000  # type: ignore[union-attr]
    assert rule.holds([1000, 100], [100, 100]) == [None, None]
    assert cap_each([0.8, 0.1, 0.1], [0.5, 1.0, 1.0]) == [0.5, 0.25, 0.25]
    with pytest.raises(Exception, match="--max-growth"):
        Plausibility(growth=0.5)
