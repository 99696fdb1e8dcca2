"""State folders: injective names, ids checked on load, one ingest at a time, and the
commit rule (a round counts once its checkpoint is published)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from fedrc_edge.cli import main
from fedrc_edge.edge.state_dir import StateDir, encode_id, state_file_name
from fedrc_edge.errors import FedrcError
from fedrc_edge.formats.header import Header

from .helpers import header

SHAPES = {"w": (2,)}



def _base_header(rnd: int, *merged: str) -> Header:
    """A global checkpoint's header of round ``rnd`` merged from edge checkpoints with the
    sha256s ``merged`` (what the state folder reads of a base)."""
    h = header(kind="global", round_=rnd)
    h["children"] = [dict(h["children"][0], kind="edge", sha256=sha) for sha in merged]
    return Header.from_json(h)

def _b(name: str) -> str:
    """A stand-in base checkpoint's sha256."""
    return hashlib.sha256(name.encode()).hexdigest()


@given(st.text(min_size=1, max_size=300), st.text(min_size=1, max_size=300))
def test_state_names_are_injective_and_safe(a: str, b: str) -> None:
    na, nb = encode_id(a), encode_id(b)
    assert (na == nb) == (a == b)
    assert "/" not in na and "\x00" not in na and na not in (".", "..") and len(na) <= 200


def test_lookalike_ids_get_their_own_files() -> None:
    names = {state_file_name("vehicle", i) for i in ("a/b", "a_b", "a%2Fb", "a b", "A/b")}
    assert len(names) == 5


def _commit(sd: StateDir, round_: int, base: str, ckpt: Path, text: str, value: float,
            publish: bool = True) -> str:
    """Commit a state that says a checkpoint with content ``text`` was written to ``ckpt``;
    ``publish`` writes that file (what ingest does last)."""
    sha = hashlib.sha256(text.encode()).hexdigest()
    sd.commit(round_, base, ckpt, sha, len(text.encode()),
              {("vehicle", "a/b"): {"c.w": torch.full((2,), value)}})
    if publish:
        ckpt.write_text(text)
    return sha


def test_a_round_counts_once_its_checkpoint_is_published(tmp_path: Path) -> None:
    root, c1, c2 = tmp_path / "s", tmp_path / "e1.fedrc", tmp_path / "e2.fedrc"
    with StateDir(root, "m", "scaffold") as sd:
        sd.resolve(_b("b0"), _base_header(0))
        assert sd.load("vehicle", "a/b", SHAPES) == {}
        _commit(sd, 1, _b("b0"), c1, "r1", 1.0)
    with StateDir(root, "m", "scaffold") as sd:
        sd.resolve(_b("b1"), _base_header(1))
        assert torch.equal(sd.load("vehicle", "a/b", SHAPES)["c.w"], torch.full((2,), 1.0))
        # round 2 switches the pointer, then dies before its checkpoint is published
        sha2 = _commit(sd, 2, _b("b1"), c2, "r2", 2.0, publish=False)
    with StateDir(root, "m", "scaffold") as sd:
        sd.resolve(_b("b1"), _base_header(1))  # the same base: round 2 is redone
        assert torch.equal(sd.load("vehicle", "a/b", SHAPES)["c.w"], torch.full((2,), 1.0))
    with StateDir(root, "m", "scaffold") as sd:  # ... or it was merged and the file moved
        sd.resolve(_b("b2"), _base_header(2, sha2))
        assert torch.equal(sd.load("vehicle", "a/b", SHAPES)["c.w"], torch.full((2,), 2.0))
    c2.write_text("r2")
    with StateDir(root, "m", "scaffold") as sd, pytest.raises(FedrcError, match="already"):
        sd.resolve(_b("b1"), _base_header(1))  # round 2 done: not its base again


def test_load_checks_the_id_model_and_strategy(tmp_path: Path) -> None:
    root, c1 = tmp_path / "s", tmp_path / "e1.fedrc"
    with StateDir(root, "m", "scaffold") as sd:
        sd.resolve(_b("b0"), _base_header(0))
        _commit(sd, 1, _b("b0"), c1, "x", 1.0)
    folder = root / json.loads((root / "CURRENT").read_text())["folder"]
    shutil.copy(folder / state_file_name("vehicle", "a/b"),
                folder / state_file_name("vehicle", "a_b"))
    with StateDir(root, "m", "scaffold") as sd:
        sd.resolve(_b("b1"), _base_header(1))
        with pytest.raises(FedrcError, match="holds the state of vehicle 'a/b', not vehicle"):
            sd.load("vehicle", "a_b", SHAPES)
    with StateDir(root, "other-model", "scaffold") as sd:
        sd.resolve(_b("b1"), _base_header(1))
        with pytest.raises(FedrcError, match="state of model 'm'"):
            sd.load("vehicle", "a/b", SHAPES)


def test_a_second_ingest_on_one_state_folder_is_refused(
        tmp_path: Path, example_logs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--strategy", "scaffold", "--input-size", "32x32", "--out", str(g0)]) == 0
    args = ["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
            "--local-steps", "1", "--state-dir", str(tmp_path / "s"), "--out",
            str(tmp_path / "e.fedrc")]
    with StateDir(tmp_path / "s", "deeplabv3plus-tiny", "scaffold"):  # another ingest's hold
        capsys.readouterr()
        assert main(args) == 3
        assert "another ingest is using this state folder" in capsys.readouterr().err
    assert not (tmp_path / "e.fedrc").exists()
    assert main(args) == 0  # once it is free


def test_an_older_base_never_moves_the_state_back(
        tmp_path: Path, example_logs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A folder at round 2 refuses round 0's global (it would write round 1 and point
    CURRENT back at it); nothing in the folder changes."""
    g0, g1 = tmp_path / "g0.fedrc", tmp_path / "g1.fedrc"
    state = tmp_path / "s"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--strategy", "scaffold", "--input-size", "32x32", "--out", str(g0)]) == 0

    def ingest(base: Path, out: Path) -> list[str]:
        return ["ingest", str(example_logs / "city-a"), "--base", str(base), "--edge-id", "a",
                "--local-steps", "1", "--state-dir", str(state), "--out", str(out)]

    assert main(ingest(g0, tmp_path / "e1.fedrc")) == 0
    assert main(["merge", str(tmp_path / "e1.fedrc"), "--base", str(g0), "--out", str(g1)]) == 0
    assert main(ingest(g1, tmp_path / "e2.fedrc")) == 0
    before = {p: p.read_bytes() for p in state.rglob("*") if p.is_file()}
    assert json.loads((state / "CURRENT").read_text())["round"] == 2
    capsys.readouterr()
    assert main(ingest(g0, tmp_path / "old.fedrc")) == 3
    err = capsys.readouterr().err
    assert "state is at round 2" in err and "base is round 0" in err, err
    assert {p: p.read_bytes() for p in state.rglob("*") if p.is_file()} == before
    assert not (tmp_path / "old.fedrc").exists()
