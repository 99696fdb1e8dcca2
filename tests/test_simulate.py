"""`fedrc simulate` and `fedrc report` on the example logs: a short run, resumed."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.experiments.records import MetricsRow, Scores
from fedrc_edge.experiments.report import rounds_to_target


def _experiment(tmp_path: Path, logs: Path, rounds: int) -> Path:
    p = tmp_path / "exp.toml"
    p.write_text(f'''
logs = "{logs}"
test = "{logs / 'test'}"
out = "{tmp_path / 'out'}"
model = "deeplabv3plus-tiny"
label_space = "camvid11"
input_size = [32, 48]
rounds = {rounds}
seeds = [0, 1]
local_steps = 1
batch_size = 4
lr = 1e-3
[[strategy]]
name = "fedavg"
[[strategy]]
name = "fedrc"
''')
    return p


def test_simulate_resumes_and_reports(tmp_path: Path, example_logs: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    exp = _experiment(tmp_path, example_logs, 1)
    assert main(["simulate", str(exp)]) == 0
    assert "resuming" not in capsys.readouterr().err
    out = tmp_path / "out"
    first = (out / "fedavg-seed0" / "global-r001.fedrc").stat().st_mtime_ns
    exp = _experiment(tmp_path, example_logs, 2)  # extend: round 1 is not redone
    assert main(["simulate", str(exp)]) == 0
    # 2 strategies x 2 seeds: 4 runs, of whose 8 rounds the first 4 were there
    assert "resuming: 4 of 8 rounds are done already, 4 to run" in capsys.readouterr().err
    assert (out / "fedavg-seed0" / "global-r001.fedrc").stat().st_mtime_ns == first
    assert main(["simulate", str(exp)]) == 0
    assert "everything done already: 8 rounds of 4 runs" in capsys.readouterr().err
    # a finished run is its metrics rows: without its globals (another machine ran it,
    # metrics.csv was copied here) it is not run again
    shutil.rmtree(out / "fedrc-seed1")
    assert main(["simulate", str(exp)]) == 0
    assert "everything done already: 8 rounds of 4 runs" in capsys.readouterr().err
    assert not (out / "fedrc-seed1").exists()
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    whole = [r for r in rows if r["group"] == ""]
    assert len(whole) == 2 * 2 * 2 * 2  # strategies x seeds x rounds x definitions
    assert {r["definition"] for r in rows} == {"paper", "dataset"}
    # and the same for each test subfolder (a city here): evaluate --by-folder's groups
    assert sorted({r["group"] for r in rows} - {""}) == ["city-a", "city-b"]
    assert len(rows) == 3 * len(whole)
    for name in ("convergence-paper.png", "convergence-dataset.png", "gaussians.png",
                 "report.md", "report.json", "confusion-fedavg.png", "confusion-fedrc.png"):
        assert (out / name).is_file()
    assert "![fedrc](confusion-fedrc.png)" in (out / "report.md").read_text()
    assert not (out / "fedrc-seed0" / "r001").exists()  # old edge files cleaned up
    (out / "report.md").unlink()
    assert main(["report", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert "Rounds to 95%" in report and "Per test group" in report
    assert "| fedrc | " in report.split("Per test group")[1]


def test_rounds_to_target_hand_computed() -> None:
    """Target 95% of FedAvg's best mean (100 -> 95), held 3 rounds, horizon the cap (5)."""
    def run(name: str, *seeds: list[float]) -> dict[int, dict[int, MetricsRow]]:
        return {s: {i + 1: MetricsRow(f"{name}-seed{s}", name, s, i + 1, "paper", Scores(
            v, v, v, v)) for i, v in enumerate(values)} for s, values in enumerate(seeds)}

    c = {"fedavg": run("fedavg", [10, 40, 96, 97, 100], [10, 40, 60, 80, 100]),
         "fedrc": run("fedrc", [96, 97, 98, 97, 99], [30, 96, 94, 99, 99])}
    r = rounds_to_target(c)
    assert r is not None and r.horizon == 5 and r.plateau is None
    m = r.metrics["mIoU"]
    assert m.target == 95.0
    assert m.rounds["fedavg"].by_seed == {0: 3, 1: None}  # seed 1: only round 5 >= 95
    assert m.rounds["fedrc"].by_seed == {0: 1, 1: None}  # seed 1: 94 breaks the hold
    assert m.rounds["fedavg"].median() == 3 and m.rounds["fedrc"].median() == 1
    assert m.fedrc_reduction == (3 - 1) / 3


def test_the_example_experiment_works_wherever_it_is_copied(tmp_path: Path,
                                                           example_logs: Path) -> None:
    from fedrc_edge.experiments.simulation import load_experiment

    src = Path(__file__).resolve().parents[1] / "examples" / "example-experiment.toml"
    copy = tmp_path / "elsewhere" / "exp.toml"
    copy.parent.mkdir()
    copy.write_text(src.read_text())
    exp = load_experiment(copy)
    assert exp.logs == example_logs.resolve() and exp.test == (example_logs / "test").resolve()
    assert [e.name for e in exp.edges] == ["city-a", "city-b"]


def test_shards_share_one_output_folder(tmp_path: Path, example_logs: Path) -> None:
    exp = _experiment(tmp_path, example_logs, 1)
    assert main(["simulate", str(exp), "--shard", "1/2"]) == 0
    assert main(["simulate", str(exp), "--shard", "2/2"]) == 0
    with open(tmp_path / "out" / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    keys = [(r["run"], r["round"], r["definition"]) for r in rows if r["group"] == ""]
    assert len(keys) == len(set(keys)) == 2 * 2 * 1 * 2
    assert {r["run"] for r in rows} == {"fedavg-seed0", "fedavg-seed1", "fedrc-seed0",
                                        "fedrc-seed1"}
    assert main(["simulate", str(exp), "--shard", "3/2"]) == 2


def test_an_entry_has_its_own_rounds_and_its_weighting_in_its_label(tmp_path: Path,
                                                                      example_logs: Path) -> None:
    from fedrc_edge.experiments.simulation import load_experiment

    exp = _experiment(tmp_path, example_logs, 3)
    exp.write_text(exp.read_text() + '[[strategy]]\nname = "feddyn"\nweighting = "fedrc"\n'
                   'rounds = 1\nseeds = [4]\n')
    runs = {(r.label, r.seed): r.rounds for r in load_experiment(exp).runs()}
    assert runs == {("fedavg", 0): 3, ("fedavg", 1): 3, ("fedrc", 0): 3, ("fedrc", 1): 3,
                    ("feddyn+fedrc", 4): 1}


def test_an_attacked_run_and_a_robust_rule(tmp_path: Path, example_logs: Path) -> None:
    """``attack`` rewrites city-a's checkpoint from round 2 (x1000 its update), with the
    screen off the global follows it; ``robust = {rule = "clip"}`` bounds it to 2 x the
    lower median update norm (city-b's, honest), recorded in the global's header."""
    from fedrc_edge.formats.checkpoint import load_all, read_header

    exp = _experiment(tmp_path, example_logs, 2)
    text = exp.read_text().split("[[strategy]]")[0].replace("seeds = [0, 1]", "seeds = [0]")
    attack = 'attack = {edges = ["city-a"], kind = "scale", factor = 1000.0, from_round = 2}'
    exp.write_text(text + 'max_update_ratio = 1e9\n'
                   '[[strategy]]\nname = "fedavg"\nlabel = "honest"\n'
                   f'[[strategy]]\nname = "fedavg"\nlabel = "attacked"\n{attack}\n'
                   f'[[strategy]]\nname = "fedavg"\nlabel = "attacked/clip"\n{attack}\n'
                   'robust = {rule = "clip", clip_factor = 2.0}\n')
    assert main(["simulate", str(exp)]) == 0
    out = tmp_path / "out"

    def step(run: str) -> float:
        _, g1 = load_all(out / f"{run}-seed0" / "global-r001.fedrc")
        _, g2 = load_all(out / f"{run}-seed0" / "global-r002.fedrc")
        return sum(float((g2[k].double() - g1[k].double()).square().sum())
                   for k in g1 if k.endswith(".weight")) ** 0.5

    # round 1 (before the attack) of the attacked run is the honest run's, copied
    assert (out / "attacked-seed0" / "global-r001.fedrc").read_bytes() == (
        out / "honest-seed0" / "global-r001.fedrc").read_bytes()
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(int(x["round"]) for x in rows if x["run"] == "attacked-seed0"
                  and x["group"] == "" and x["definition"] == "paper") == [1, 2]
    honest, attacked, clipped = step("honest"), step("attacked"), step("attacked_clip")
    assert attacked > 100 * honest
    assert clipped < 3 * honest
    assert (out / "confusion-attacked_clip.png").is_file()  # a label with "/" is a file name
    rec = read_header(out / "attacked_clip-seed0" / "global-r002.fedrc").screening
    assert rec is not None and rec.robust is not None and rec.robust["rule"] == "clip"
    assert rec.robust["scales"]["parameters"]["city-b"] == 1.0  # type: ignore[index]


def test_the_experiment_record_fills_defaults_and_round_trips() -> None:
    """formats/experiment.md's defaults, by hand; the record written back and read again is
    the same record; an entry's own seeds and rounds override the file's."""
    from fedrc_edge.experiments.records import ExperimentFile, RobustSpec

    doc = {"logs": "logs", "out": "out", "seeds": [3, 4], "robust": {"rule": "median"},
           "strategy": [
               {"name": "fedprox", "mu": 0.01, "label": "prox"},
               {"name": "feddyn", "weighting": "fedrc", "rounds": 2, "seeds": [9],
                "attack": {"edges": ["city-a"], "kind": "flip", "from_round": 2},
                "robust": {"rule": "trimmed-mean", "trim_beta": 0.2, "tiers": "both"},
                "max_update_ratio": 5.0}]}
    f = ExperimentFile.from_json(doc)
    assert (f.rounds, f.input_size, f.lr, f.keep, f.model) == (10, (64, 96), 3e-4, "globals",
                                                               "deeplabv3plus-tiny")
    assert f.strategy[0].params == (("mu", 0.01),)
    assert f.robust == RobustSpec("median", (), "cloud")
    assert ExperimentFile.from_json(f.to_json()) == f
    assert f.to_json()["seeds"] == [3, 4] and "test" not in f.to_json()
    runs = [(r.label, r.seed, r.rounds, r.dirname) for r in f.runs()]
    assert runs == [("prox", 3, 10, "prox-seed3"), ("prox", 4, 10, "prox-seed4"),
                    ("feddyn+fedrc", 9, 2, "feddyn_fedrc-seed9")]
    rules = f.rules(f.strategy[1])
    assert (rules.robust_tiers, rules.max_update_ratio) == ("both", 5.0)
    assert rules.at("edge") is not None and rules.attack is not None
    assert f.rules(f.strategy[0]).at("edge") is None  # the file's median, at the cloud
    assert f.strategy[1].without_attack() == ExperimentFile.from_json(
        {**doc, "strategy": [{k: v for k, v in doc["strategy"][1].items()
                              if k not in ("attack", "seeds")}]}).strategy[0]


def test_a_metrics_row_is_written_as_it_was_read() -> None:
    """metrics.csv's cells survive a read and a write byte for byte (a resumed run
    rewrites the table): scores as Python prints a float, empty cells empty."""
    from fedrc_edge.experiments.records import COLUMNS, MetricsRow

    cells = dict(zip(COLUMNS, ["fedrc-seed0", "fedrc", "0", "3", "paper", "1.5488529623827154",
                               "20.295306184863644", "", "3.8", "36.5", "", "9/9/7/7/5/3",
                               "1.97", "city-a", "4421380", ""], strict=True))
    row = MetricsRow.from_csv(cells)
    assert row.to_csv() == cells
    assert (row.round, row.value("mIoU"), row.scores.mRecall) == (3, 1.5488529623827154, None)
    assert (row.bytes_up, row.bytes_down) == (4421380, None)
