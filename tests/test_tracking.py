"""TensorBoard event files from ingest, merge and simulate, read back with TensorBoard's own
reader (`EventAccumulator`), each value checked against what the command wrote elsewhere:
the checkpoint header, metrics.csv."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import read_header

pytest.importorskip("tensorboard", reason="tensorboard is in the test extras")
from tensorboard.backend.event_processing.event_accumulator import (  # noqa: E402
    EventAccumulator,
)


def _scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)]
            for tag in acc.Tags()["scalars"]}


def test_ingest_and_merge_events(tmp_path: Path, example_logs: Path, g0: Path) -> None:
    tb = tmp_path / "tb"
    edges = []
    for city in ("city-a", "city-b"):
        edges.append(tmp_path / f"{city}.fedrc")
        assert main(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", city,
                     "--local-steps", "3", "--edge-rounds", "2", "--tensorboard", str(tb),
                     "--out", str(edges[-1])]) == 0
    got = _scalars(tb / "edge-city-a" / "round-001")
    kids = {c["id"]: c for c in read_header(edges[0]).to_json()["children"]}
    for vid, kid in kids.items():
        steps = got[f"loss/{vid}"]
        assert [s for s, _ in steps] == list(range(1, 7))  # 3 steps x 2 edge rounds
        # the header's final_loss is the last edge round's mean task loss
        assert kid["final_loss"] == pytest.approx(sum(v for _, v in steps[3:]) / 3, rel=1e-6)
        assert got[f"lr/{vid}"] == [(1, pytest.approx(3e-4)), (2, pytest.approx(3e-4))]
        assert all(v > 0 for _, v in got[f"samples_per_s/{vid}"])
    g1 = tmp_path / "g1.fedrc"
    assert main(["merge", *map(str, edges), "--base", str(g0), "--tensorboard", str(tb),
                 "--out", str(g1)]) == 0
    cloud = _scalars(tb / "cloud")
    header = read_header(g1).to_json()
    for c in header["children"]:
        assert cloud[f"weight/{c['id']}"] == [(1, pytest.approx(c["weight"], rel=1e-6))]
        assert cloud[f"distance/{c['id']}"] == [(1, pytest.approx(c["distance"], rel=1e-6))]
        norm = header["screening"]["update_norms"][c["id"]]
        assert cloud[f"update_norm/{c['id']}"] == [(1, pytest.approx(norm, rel=1e-6))]


def test_simulate_events_are_metrics_csv(tmp_path: Path, example_logs: Path) -> None:
    exp = tmp_path / "exp.toml"
    exp.write_text(f'logs = "{example_logs}"\nout = "{tmp_path / "out"}"\nrounds = 2\n'
                   'input_size = [32, 32]\nlocal_steps = 1\n\n[[strategy]]\nname = "fedrc"\n')
    tb = tmp_path / "tb"
    assert main(["simulate", str(exp), "--tensorboard", str(tb)]) == 0
    got = _scalars(tb / "fedrc-seed0")
    with open(tmp_path / "out" / "metrics.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["group"] == ""]  # the whole test set
    for row in rows:
        for m in ("mIoU", "mF1"):
            pts = dict(got[f"{row['definition']}/{m}"])
            assert math.isclose(pts[int(row["round"])], float(row[m]), rel_tol=1e-6)
    assert {s for s, _ in got["weight/city-a"]} == {1, 2}


def test_tensorboard_is_refused_before_work_without_the_extra(
        tmp_path: Path, example_logs: Path, g0: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "tensorboard", None)  # as if not installed
    capsys.readouterr()
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--tensorboard", str(tmp_path / "tb"), "--out", str(tmp_path / "e.fedrc")]) == 2
    assert "pip install 'fedrc-edge[tensorboard]'" in capsys.readouterr().err
    assert not (tmp_path / "tb").exists() and not (tmp_path / "e.fedrc").exists()
