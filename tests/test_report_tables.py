"""The report's sensitivity table, its table at the shortest runs' last round and its
composition table, on curves whose rounds-to-target are worked out by hand below."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from fedrc_edge.experiments.records import COLUMNS, LITERAL, METRICS
from fedrc_edge.experiments.report import write_report

# FedAvg never gains under 1 point a round over 5 rounds, so the horizon is the cap, 8;
# the best of its mean is 51: targets 45.9 (90%), 48.45 (95%), 49.98 (98%).
CURVES = {
    "fedavg": [10, 20, 30, 40, 45, 48, 50, 51],
    "fedrc": [20, 40, 46, 49, 50, 51, 52, 52],
    "feddyn": [5, 10, 15, 20],  # an entry with rounds = 4
    "feddyn+fedrc": [6, 12, 18, 24],
}


def _table(out: Path) -> None:
    out.mkdir()
    (out / "experiment.toml").write_text('rounds = 8\n[[strategy]]\nname = "feddyn"\n'
                                         'rounds = 4\n')
    with open(out / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for strat, values in CURVES.items():
            for seed in (0, 1):
                for rnd, v in enumerate(values, start=1):
                    for definition in ("paper", "dataset"):
                        w.writerow({"run": f"{strat}-seed{seed}", "strategy": strat,
                                    "seed": seed, "round": rnd, "definition": definition,
                                    **{m: v for m in (*METRICS, *LITERAL)}, "group": ""})


def test_sensitivity_rounds_by_hand(tmp_path: Path) -> None:
    _table(tmp_path / "x")
    doc = write_report(tmp_path / "x").to_json()
    rows = {(r["target"], r["hold"]): r for r in doc["definitions"]["paper"]["sensitivity"]}
    assert len(rows) == 9
    # 90%: FedAvg first >= 45.9 at round 6 (6, 7, 8 hold 3; 5 rounds run past the cap),
    # FedRC at round 3 (46, 49, 50, 51, 52 hold 5)
    assert rows[(0.90, 1)]["fedavg"]["median"] == 6 and rows[(0.90, 1)]["fedrc"]["median"] == 3
    assert rows[(0.90, 3)]["reduction"] == (6 - 3) / 6
    assert rows[(0.90, 5)]["fedavg"]["censored"] == 2 and rows[(0.90, 5)]["reduction"] is None
    assert rows[(0.90, 5)]["fedrc"]["median"] == 3
    # 95%: 48.45 first at 7 for FedAvg (only 2 rounds left: hold 3 censored), 4 for FedRC
    assert abs(rows[(0.95, 1)]["value"] - 48.45) < 1e-9
    assert rows[(0.95, 1)]["reduction"] == (7 - 4) / 7
    assert rows[(0.95, 3)]["fedavg"]["censored"] == 2 and rows[(0.95, 5)]["fedrc"]["median"] == 4
    # 98%: 49.98 at 7 for FedAvg, 5 for FedRC (5..9 runs past the cap: hold 5 censored)
    assert rows[(0.98, 1)]["reduction"] == (7 - 5) / 7
    assert rows[(0.98, 5)]["fedrc"]["censored"] == 2
    md = (tmp_path / "x" / "report.md").read_text()
    assert "| 90% | 1 | 45.90 | 6 (0/2 censored) | 3 (0/2 censored) | 50.0% |" in md
    assert "| 95% | 3 | 48.45 | > 8 (2/2 censored) | 4 (0/2 censored) | n/a" in md


def test_short_runs_compared_at_their_last_round(tmp_path: Path) -> None:
    _table(tmp_path / "x")
    doc = write_report(tmp_path / "x").to_json()
    paper = doc["definitions"]["paper"]
    # the final table at the horizon (8) gives the 4-round entries at their own last round
    assert paper["final"]["fedavg"]["round"] == 8 and paper["final"]["feddyn"]["round"] == 4
    at4 = paper["final_at_shortest"]
    assert at4["fedavg"]["mIoU"]["mean"] == 40 and at4["fedrc"]["mIoU"]["mean"] == 49
    (pair,) = paper["compositions"]
    assert pair["rule"] == "feddyn" and pair["round"] == 4
    assert (pair["default"]["mIoU"]["mean"], pair["composed"]["mIoU"]["mean"]) == (20, 24)
    md = (tmp_path / "x" / "report.md").read_text()
    assert "| feddyn | 4 | 20.00 ± 0.00 / 20.00 | 24.00 ± 0.00 / 24.00 | +4.00 |" in md
    # a 4-round run is censored at its own last round, not at the horizon
    rtt = paper["rounds_to_target"]["mIoU"]["rounds"]["feddyn"]
    assert rtt["horizon"] == 4 and rtt["censored"] == 2
    json.dumps(doc)


def test_the_pareto_front_by_hand(tmp_path: Path) -> None:
    """Three algorithms: A fast and unfair, B slow and fair, C slower than B and less fair
    (beaten by B on both); a censored seed counts at the horizon."""
    from fedrc_edge.experiments.pareto import pareto_markdown, pareto_points, plot_pareto
    from fedrc_edge.maths.convergence import Reached

    class Row:
        def __init__(self, v: float) -> None:
            self.v = v

        def value(self, m: str) -> float:
            return self.v

    rounds = {"A": Reached({0: 5, 1: 7}, 20), "B": Reached({0: 10, 1: None}, 20),
              "C": Reached({0: 16, 1: 18}, 20)}
    worst = {"A": {0: {20: Row(10.0)}, 1: {20: Row(12.0)}},
             "B": {0: {19: Row(15.0), 20: Row(20.0)}, 1: {20: Row(18.0)}},
             "C": {0: {20: Row(14.0)}, 1: {20: Row(16.0)}}}
    points = {p.strategy: p for p in pareto_points(rounds, worst, 20)}  # type: ignore[arg-type]
    assert points["A"].front and points["B"].front and not points["C"].front
    assert points["B"].x() == [10, 20] and points["B"].censored == 1
    assert points["B"].worst == {0: 20.0, 1: 18.0}  # at the horizon, not the last row seen
    md = "\n".join(pareto_markdown(list(points.values()), "p.png"))
    assert "| B | >15.0 [10, >20] (1 of 2 not reached) | 19.00 [18.00, 20.00] | yes |" in md
    assert "| C | 17.0 [16, 18] | 15.00 [14.00, 16.00] |  |" in md
    plot_pareto(list(points.values()), tmp_path / "p.png", "t")
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_references_labelled_in_another_case_are_the_references(tmp_path: Path) -> None:
    """The paper's table spells FedAvg and FedRC so (experiments/camvid-table.toml's
    labels): the report finds them, and its rounds to target are the ones worked out by
    hand above (95%, hold 3: FedAvg censored, FedRC 4)."""
    _table(tmp_path / "x")
    path = tmp_path / "x" / "metrics.csv"
    text = path.read_text().replace("fedavg-seed", "FedAvg-seed").replace(",fedavg,", ",FedAvg,")
    path.write_text(text.replace("fedrc-seed", "FedRC-seed").replace(",fedrc,", ",FedRC,"))
    md = (tmp_path / "x").joinpath("report.md")
    write_report(tmp_path / "x")
    assert "| 95% | 3 | 48.45 | > 8 (2/2 censored) | 4 (0/2 censored) | n/a" in md.read_text()


def test_bytes_per_round_and_to_target_by_hand(tmp_path: Path) -> None:
    """Issue 46: each round moves 100 bytes up and 10 x round down; FedRC holds the 95%
    target (48.45) 3 rounds from round 4 (49, 50, 51), so its bytes to target are
    4 x 100 + 10 x (1 + 2 + 3 + 4) = 500 for both seeds; FedAvg never holds it (7 and 8
    only: censored)."""
    out = tmp_path / "b"
    out.mkdir()
    (out / "experiment.toml").write_text('rounds = 8\n[[strategy]]\nname = "fedrc"\n')
    with open(out / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for strat in ("fedavg", "fedrc"):
            for seed in (0, 1):
                for rnd, v in enumerate(CURVES[strat], start=1):
                    for definition in ("paper", "dataset"):
                        w.writerow({"run": f"{strat}-seed{seed}", "strategy": strat,
                                    "seed": seed, "round": rnd, "definition": definition,
                                    **{m: v for m in (*METRICS, *LITERAL)}, "group": "",
                                    "bytes_up": 100, "bytes_down": 10 * rnd})
    doc = write_report(out).to_json()
    rows = {b["strategy"]: b for b in doc["definitions"]["paper"]["bytes"]}
    assert rows["fedrc"]["up_per_round"] == 100 and rows["fedrc"]["down_per_round"] == 45
    assert rows["fedrc"]["total"] == 8 * 100 + 10 * 36
    assert rows["fedrc"]["to_target_by_seed"] == {"0": 500, "1": 500}
    assert rows["fedrc"]["to_target"] == 500
    assert rows["fedavg"]["to_target"] is None
    assert rows["fedavg"]["to_target_by_seed"] == {"0": None, "1": None}
    md = (out / "report.md").read_text()
    assert "| fedrc | 0.00 | 0.00 | 0.0 | 0.0 |" in md  # MiB: tiny, but a row
    assert "| fedavg | 0.00 | 0.00 | 0.0 | censored |" in md
