"""The base's rules are the rules (issue 47, item 1): an edge whose strategy record differs
from its base's in any field is refused at `merge --base` and in the federation's check
pass, alone or beside honest edges, signed or not, and the global carries the base's
record. The tampered edges are written here from the safetensors reader's view of an
honest edge (header edited as JSON, re-signed with the edge's own key), not by the merge.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import safetensors
import safetensors.torch

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import write_checkpoint
from fedrc_edge.formats.signing import load_signing_key

# each field of g0's record (fedavgm, proportion weighting, tiers cloud, beta, server_lr,
# max_weight 0.5) changed in turn, dropped, or added: (field, new value or DROP)
DROP = object()
CHANGES: list[tuple[str, Any]] = [
    ("max_weight", DROP), ("max_weight", 1.0), ("max_weight", 0.9), ("name", "fedavg"),
    ("weighting", "uniform"), ("tiers", "both"), ("tiers", DROP), ("beta", 0.0),
    ("server_lr", 2.0), ("beta", DROP), ("mu", 0.01)]


@pytest.fixture(scope="module")
def fed(tmp_path_factory: pytest.TempPathFactory, example_logs: Path) -> dict[str, Path]:
    """g0 (FedAvgM, max_weight 0.5, signed by the cloud) and the honest edges a and b,
    each signed by its own key, with a roster of the three."""
    d = tmp_path_factory.mktemp("rules")
    for name in ("cloud", "a", "b"):
        assert main(["keys", "new", "--out", str(d / "keys" / name)]) == 0
    roster = d / "roster.toml"
    roster.write_text('cloud = "keys/cloud.pub"\na = "keys/a.pub"\nb = "keys/b.pub"\n')
    g0 = d / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--strategy", "fedavgm", "--max-weight", "0.5",
                 "--out", str(g0), "--sign-key", str(d / "keys" / "cloud.key")]) == 0
    out = {"dir": d, "g0": g0, "roster": roster}
    for e, city in (("a", "city-a"), ("b", "city-b")):
        out[e] = d / f"{e}.fedrc"
        assert main(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", e,
                     "--local-steps", "1", "--out", str(out[e]), "--sign-key",
                     str(d / "keys" / f"{e}.key"), "--trusted-keys", str(roster)]) == 0
    return out


def _meta(path: Path) -> dict[str, Any]:
    with safetensors.safe_open(str(path), "pt") as f:
        return dict(json.loads(f.metadata()["fedrc"]))


def tampered(src: Path, out: Path, field: str, value: Any, key: Path | None) -> Path:
    """``src`` with ``strategy[field]`` set to ``value`` (or dropped), signed with ``key``
    (None: unsigned)."""
    head = _meta(src)
    head.pop("signer", None)
    if value is DROP:
        head["strategy"].pop(field)
    else:
        head["strategy"][field] = value
    tensors = {k: v for k, v in safetensors.torch.load_file(str(src)).items()
               if k != "__fedrc__.signature"}
    write_checkpoint(out, head, tensors, force=True,
                     sign_key=None if key is None else load_signing_key(key))
    return out


def test_g0_has_every_field_the_changes_touch(fed: dict[str, Path]) -> None:
    assert _meta(fed["g0"])["strategy"] == {"name": "fedavgm", "weighting": "proportion",
                                            "tiers": "cloud", "beta": 0.9, "server_lr": 1.0,
                                            "max_weight": 0.5}
    assert _meta(fed["a"])["strategy"] == _meta(fed["g0"])["strategy"]  # ingest: the base's


@pytest.mark.parametrize(("field", "value"), CHANGES)
@pytest.mark.parametrize("signed", [True, False])
def test_an_edge_that_changes_a_rule_is_refused_alone_and_beside_others(
        fed: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        field: str, value: Any, signed: bool) -> None:
    bad = tampered(fed["a"], tmp_path / "a-bad.fedrc", field, value,
                   fed["dir"] / "keys" / "a.key" if signed else None)
    trust = ["--trusted-keys", str(fed["roster"])] if signed else []
    for edges in ([bad], [bad, fed["b"]], [fed["b"], bad]):
        capsys.readouterr()
        code = main(["merge", *map(str, edges), "--base", str(fed["g0"]), *trust,
                     "--out", str(tmp_path / "g1.fedrc")])
        err = capsys.readouterr().err
        assert code == 3, (edges, err)
        assert err.startswith(f"error: {bad}: strategy.{field}: "), err
        assert "its base" in err and str(fed["g0"]) in err
        assert not (tmp_path / "g1.fedrc").exists()


def test_the_honest_edges_merge_and_the_global_carries_the_bases_record(
        fed: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "g1.fedrc"
    assert main(["merge", str(fed["a"]), str(fed["b"]), "--base", str(fed["g0"]),
                 "--trusted-keys", str(fed["roster"]), "--out", str(out)]) == 0
    assert _meta(out)["strategy"] == _meta(fed["g0"])["strategy"]


def test_without_base_merge_says_it_takes_the_edges_strategy(
        fed: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The documented limit: without --base nothing holds an edge to the global's rules;
    merge says so (FedAvgM's server rule needs the base, so FedAvg edges stand in)."""
    bad = tampered(fed["a"], tmp_path / "a.fedrc", "name", "fedavg", None)
    for i, field in enumerate(("tiers", "beta", "server_lr", "max_weight")):
        bad = tampered(bad, tmp_path / f"a{i}.fedrc", field, DROP, None)
    capsys.readouterr()
    assert main(["merge", str(bad), "--out", str(tmp_path / "g1.fedrc")]) == 0
    err = capsys.readouterr().err
    assert "no --base: merged by the strategy the edges report (fedavg" in err


def test_the_federations_check_pass_refuses_it_as_a_failed_claim(
        fed: dict[str, Path], tmp_path: Path) -> None:
    """The cloud runner's one pass over a round's contributions (before any merge) holds
    each to the round's global's rules."""
    from fedrc_edge.cloud.runner import _precheck
    from fedrc_edge.files.storage import location
    from fedrc_edge.formats.checkpoint import read_header
    from fedrc_edge.formats.federation import Contribution, Current

    rules = read_header(fed["g0"]).strategy
    cur = Current(0, location(str(fed["g0"])), None, 0.0)
    honest = Contribution("a", location(str(fed["a"])), fed["a"].stat().st_size)
    assert _precheck(honest, cur, None, None, rules) is None
    bad = tampered(fed["a"], tmp_path / "a.fedrc", "max_weight", DROP,
                   fed["dir"] / "keys" / "a.key")
    outcome = _precheck(Contribution("a", location(str(bad)), bad.stat().st_size), cur,
                        None, None, rules)
    assert outcome is not None and outcome.kind == "failed-claim"
    assert outcome.reason.startswith("strategy.max_weight: absent, where its base "
                                     "(round 0's global) has 0.5")
