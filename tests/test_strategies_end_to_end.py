"""Every strategy through init -> ingest -> merge for several rounds on the example logs, as
separate command invocations, with state surviving between them in files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import load_all, read_header
from fedrc_edge.formats.safetensors_io import SafetensorsFile
from fedrc_edge.strategies import ALGORITHMS, make_strategy

# written from formats/strategies.md, not read from the classes
VEHICLE_STATE = {"feddyn": "g.", "scaffold": "c."}
CLOUD_STATE = {"fedavgm": "v.", "feddyn": "hbar.", "scaffold": "c.", "fedadam": "m."}
EDGE_STATE = {"feddyn": "h."}


def _ok(args: list[str]) -> None:
    assert main(args) == 0, args


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_strategy_runs_rounds_with_state(name: str, tmp_path: Path, example_logs: Path) -> None:
    g = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
         "32x48", "--strategy", name, "--out", str(g)])
    seen_states: list[dict[str, torch.Tensor]] = []
    for r in (1, 2):
        edges = []
        for city in ("city-a", "city-b"):
            e = tmp_path / f"{city}-r{r}.fedrc"
            _ok(["ingest", str(example_logs / city), "--base", str(g), "--edge-id", city,
                 "--out", str(e), "--local-steps", "2", "--batch-size", "4",
                 "--state-dir", str(tmp_path / f"state-{city}")])
            edges.append(str(e))
        nxt = tmp_path / f"g{r}.fedrc"
        _ok(["merge", *edges, "--base", str(g), "--out", str(nxt)])
        header, tensors = load_all(nxt)
        header = header.to_json()
        assert header["strategy"]["name"] == name and header["round"] == r
        if name in CLOUD_STATE:
            state = {k: v for k, v in tensors.items()
                     if k.startswith("__fedrc__." + CLOUD_STATE[name])}
            assert state, f"{name}: no cloud state in round {r}"
            seen_states.append(state)
        g = nxt
    if name in CLOUD_STATE:
        first, second = seen_states
        assert any(not torch.equal(first[k], second[k]) for k in first)  # state advanced
    root = tmp_path / "state-city-a"
    pointer = root / "CURRENT"
    folder = root / json.loads(pointer.read_text())["folder"] if pointer.is_file() else root
    state_files = sorted(folder.glob("*.safetensors"))
    if pointer.is_file():  # the second round's state, kept beside the first (its previous)
        assert folder.name.startswith("000002-")
        assert len(list((root / "rounds").iterdir())) == 2
    if name in VEHICLE_STATE:
        vehicles = [p for p in state_files if p.name.startswith("vehicle-")]
        assert [p.name for p in vehicles] == ["vehicle-veh-a1.safetensors",
                                              "vehicle-veh-a2.safetensors"]
        with SafetensorsFile(vehicles[0]) as f:
            assert all(t.name.startswith(VEHICLE_STATE[name]) for t in f.tensors)
    if name in EDGE_STATE:
        with SafetensorsFile(folder / "edge-city-a.safetensors") as f:
            assert all(t.name.startswith(EDGE_STATE[name]) for t in f.tensors)
    if name not in VEHICLE_STATE and name not in EDGE_STATE:
        assert state_files == []
        assert not make_strategy(name).keeps_state()


def test_state_is_not_advanced_twice_from_one_base(tmp_path: Path, example_logs: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    g = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
         "32x48", "--strategy", "scaffold", "--out", str(g)])
    args = ["ingest", str(example_logs / "city-a"), "--base", str(g), "--edge-id", "a",
            "--local-steps", "1", "--state-dir", str(tmp_path / "s")]
    _ok([*args, "--out", str(tmp_path / "e1.fedrc")])
    assert main([*args, "--out", str(tmp_path / "e2.fedrc")]) == 3
    assert "already advanced from this base" in capsys.readouterr().err
    assert not (tmp_path / "e2.fedrc").exists()


def test_merge_needs_the_base_for_server_state(tmp_path: Path, example_logs: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    g = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
         "32x48", "--strategy", "fedavgm", "--beta", "0.7", "--out", str(g)])
    e = tmp_path / "e.fedrc"
    _ok(["ingest", str(example_logs / "city-a"), "--base", str(g), "--edge-id", "a",
         "--local-steps", "1", "--state-dir", str(tmp_path / "s"), "--out", str(e)])
    assert main(["merge", str(e), "--out", str(tmp_path / "g1.fedrc")]) == 3
    assert "needs --base" in capsys.readouterr().err
    assert main(["merge", str(e), "--base", str(e), "--out", str(tmp_path / "g1.fedrc")]) == 3
    assert "is not the base the edges started from" in capsys.readouterr().err
    header, _ = load_all(g)
    header = header.to_json()
    assert header["strategy"] == {"name": "fedavgm", "weighting": "proportion",
                                  "tiers": "cloud", "beta": 0.7, "server_lr": 1.0}


def test_fedir_targets_the_global_label_histogram(tmp_path: Path, example_logs: Path) -> None:
    """Round 1: no global histogram yet, the edge's own; the global checkpoint sums the
    edges'; round 2 reweights towards it."""
    from fedrc_edge.strategies import ClientContext

    g = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
         "32x48", "--strategy", "fedir", "--out", str(g)])
    notes = []
    for r in (1, 2):
        edges = []
        for city in ("city-a", "city-b"):
            e = tmp_path / f"{city}-r{r}.fedrc"
            _ok(["ingest", str(example_logs / city), "--base", str(g), "--edge-id", city,
                 "--out", str(e), "--local-steps", "1", "--batch-size", "4"])
            edges.append(e)
            notes.append(load_all(e)[0].to_json()["provenance"]["config"]["strategy_notes"])
        nxt = tmp_path / f"g{r}.fedrc"
        _ok(["merge", *map(str, edges), "--out", str(nxt)])
        hists = [read_header(e).label_pixels for e in edges]
        assert read_header(nxt).label_pixels == tuple(
            a + b for a, b in zip(*hists, strict=True))
        g = nxt
    assert [n["fedir_target"].split()[0] for n in notes] == ["edge", "edge", "global", "global"]
    fedir = make_strategy("fedir")
    one = torch.ones(2)
    ctx = ClientContext({"w": one}, {}, {}, [1, 1], [1, 3], [1, 1], 1e-3)
    assert fedir.client(ctx).class_weights.tolist() == [1.0, 1.0]  # type: ignore[union-attr]
    ctx.global_label_pixels = None  # round 1: p_edge / p_local = (1/4, 3/4) / (1/2, 1/2)
    assert fedir.client(ctx).class_weights.tolist() == [0.5, 1.5]  # type: ignore[union-attr]


def test_init_takes_parameters_and_tiers(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    base = ["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11"]
    g = tmp_path / "g.fedrc"
    _ok([*base, "--strategy", "fedadam", "--server-lr", "0.05", "--param", "tau=1e-4",
         "--tiers", "both", "--out", str(g)])
    assert load_all(g)[0].to_json()["strategy"] == {"name": "fedadam", "weighting": "proportion",
                                          "tiers": "both", "server_lr": 0.05, "beta_1": 0.9,
                                          "beta_2": 0.99, "tau": 1e-4}
    capsys.readouterr()
    for args, why in ((["--strategy", "fedavg", "--param", "beta=0.5"], "takes no parameter"),
                      (["--strategy", "feddyn", "--tiers", "cloud"], "acts at tiers"),
                      (["--strategy", "scaffold", "--param", "control"], "KEY=VALUE")):
        assert main([*base, *args, "--out", str(tmp_path / "x.fedrc")]) == 2
        assert why in capsys.readouterr().err
