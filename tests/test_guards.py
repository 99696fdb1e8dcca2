"""Mistakes found before any work: outputs that cannot be written or are inputs, log folders
that would count drives twice or train on a held-out split."""

from __future__ import annotations

import importlib
import os
import shutil
from pathlib import Path

import pytest

from fedrc_edge.cli import main


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_unwritable_outputs_are_found_before_training(
        g0: Path, tmp_path: Path, example_logs: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    def no_training(*args: object, **kw: object) -> None:
        raise AssertionError("training started")

    monkeypatch.setattr(importlib.import_module("fedrc_edge.edge.executors"), "run_vehicle_job",
                        no_training)
    base = ["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a"]
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "missing" / "e.fedrc")]) == 3
    assert "the folder" in (e := _err(capsys)) and "does not exist; create it first" in e
    assert main([*base, "--out", str(tmp_path)]) == 3
    assert "is a folder; give a file name" in _err(capsys)
    (tmp_path / "e.fedrc").write_bytes(b"x")
    assert main([*base, "--out", str(tmp_path / "e.fedrc")]) == 3
    assert "exists; pass --force" in _err(capsys)
    assert main([*base, "--out", str(tmp_path / "x.fedrc"), "--state-dir",
                 str(tmp_path / "e.fedrc" / "state")]) == 3
    assert "--state-dir" in _err(capsys)


def test_an_output_is_never_an_input(g0: Path, tmp_path: Path, example_logs: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--out", str(g0), "--force"]) == 2
    assert "is also an input" in _err(capsys)
    e = tmp_path / "a.fedrc"
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--local-steps", "1", "--out", str(e)]) == 0
    os.link(e, tmp_path / "same-file.fedrc")
    capsys.readouterr()
    for out in (e, tmp_path / "same-file.fedrc"):  # the same path, or the same file
        assert main(["merge", str(e), "--out", str(out), "--force"]) == 2
        assert "is also an input" in _err(capsys)
    before = g0.read_bytes()
    assert main(["merge", str(e), "--base", str(g0), "--out", str(g0), "--force"]) == 2
    assert g0.read_bytes() == before


def test_log_folders_that_would_count_twice(tmp_path: Path, example_logs: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    city = example_logs / "city-a"
    capsys.readouterr()
    assert main(["stats", str(city), str(city / "veh-a1"), "--no-cache"]) == 3
    assert "is inside (or is)" in _err(capsys)
    copy = tmp_path / "edge"
    shutil.copytree(city, copy)
    shutil.copy(copy / "veh-a1" / "drive-01.mcap", copy / "veh-a2" / "drive-09.mcap")
    assert main(["stats", str(copy), "--no-cache"]) == 3
    assert "the same log twice" in (e := _err(capsys)) and "drive-09.mcap" in e


def test_a_held_out_split_is_not_a_vehicle(g0: Path, tmp_path: Path, example_logs: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["ingest", str(example_logs), "--base", str(g0), "--edge-id", "all",
                 "--out", str(tmp_path / "e.fedrc")]) == 3
    assert "test looks like a held-out split" in _err(capsys)
    test = example_logs / "test"
    assert main(["ingest", str(test), "--base", str(g0), "--edge-id", "t",
                 "--out", str(tmp_path / "t.fedrc")]) == 3
    assert "--allow-splits" in _err(capsys)
    assert not (tmp_path / "t.fedrc").exists()


def test_read_only_commands_take_a_held_out_split(g0: Path, tmp_path: Path,
                                                  example_logs: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """The split guard belongs to training: reports and scores read test/ as it is."""
    test = example_logs / "test"
    log = sorted(test.rglob("*.mcap"))[0]
    for argv in (["stats", str(test), "--no-cache"], ["inspect", str(log)],
                 ["evaluate", str(g0), str(test)],
                 ["predict", str(g0), str(test), "--out", str(tmp_path / "p.mcap")]):
        capsys.readouterr()
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 0, (argv, err)
        assert "held-out split" not in err
    assert main(["stats", str(test), "--allow-splits"]) == 2  # it trains nothing: no such flag
