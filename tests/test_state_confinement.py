"""A state folder is confined to itself (issue 23): it never follows a link or a path out of
itself, never deletes what it did not write, refuses a missing or damaged `CURRENT` beside
rounds (naming the repair), and creates nothing when it refuses. Each attack is run, and
every file around the state folder is checked to be as it was."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.edge import state_dir
from fedrc_edge.files import storage


def _run(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, err.getvalue()


def _tree(root: Path) -> dict[str, bytes | str]:
    """Every entry under ``root`` (links as their targets, never followed)."""
    out: dict[str, bytes | str] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "-> " + os.readlink(p)
        elif p.is_file():
            out[rel] = p.read_bytes()
        elif p.is_dir():
            out[rel] = "dir"
    return out


@pytest.fixture
def fed(tmp_path: Path, example_logs: Path) -> dict[str, Path]:
    """A SCAFFOLD edge one round in: state folder S at round 1, and g1 to ingest next."""
    g0, g1, e1 = tmp_path / "g0.fedrc", tmp_path / "g1.fedrc", tmp_path / "e1.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--strategy", "scaffold", "--input-size", "32x32", "--out", str(g0)]) == 0
    state = tmp_path / "S"
    assert _run(_ingest(example_logs, g0, state, e1))[0] == 0
    assert main(["merge", str(e1), "--base", str(g0), "--out", str(g1)]) == 0
    other = tmp_path / "other-project"
    other.mkdir()
    (other / "thesis.tex").write_text("years of work")
    return {"g0": g0, "g1": g1, "state": state, "other": other, "root": tmp_path,
            "logs": example_logs}


def _ingest(logs: Path, base: Path, state: Path, out: Path) -> list[str]:
    return ["ingest", str(logs / "city-a"), "--base", str(base), "--edge-id", "city-a",
            "--local-steps", "1", "--state-dir", str(state), "--out", str(out)]


def _attack(fed: dict[str, Path], damage: Callable[[Path], None], *words: str) -> None:
    """Damage the state folder, ingest the next round: exit 3 with one line holding
    ``words``, no output, and nothing changed anywhere (the state folder included)."""
    damage(fed["state"])
    before = _tree(fed["root"])
    out = fed["root"] / "e2.fedrc"
    code, err = _run(_ingest(fed["logs"], fed["g1"], fed["state"], out))
    lines = err.strip().splitlines()
    assert code == 3 and len(lines) == 1 and lines[0].startswith("error: "), lines
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not out.exists()
    assert _tree(fed["root"]) == before


def _pointer(state: Path, **changes: object) -> None:
    doc = json.loads((state / "CURRENT").read_text())
    doc.update(changes)
    (state / "CURRENT").write_text(json.dumps(doc))


def test_a_linked_rounds_folder_is_refused_and_nothing_elsewhere_deleted(
        fed: dict[str, Path]) -> None:
    def link(state: Path) -> None:
        shutil.copytree(state / "rounds", fed["other"] / "rounds-copy")
        shutil.rmtree(state / "rounds")
        (state / "rounds").symlink_to(fed["other"])

    _attack(fed, link, "rounds: is not a folder of this state folder", "links")
    assert (fed["other"] / "thesis.tex").read_text() == "years of work"


@pytest.mark.parametrize("field, value", [("folder", "../outside"),
                                          ("previous", "../../../../etc"),
                                          ("folder", "rounds/../../x"),
                                          ("checkpoint_sha256", "zz")])
def test_a_pointer_out_of_the_folder_is_refused(fed: dict[str, Path], field: str,
                                                value: str) -> None:
    (fed["root"] / "outside").mkdir()
    _attack(fed, lambda s: _pointer(s, **{field: value}), "CURRENT: state pointer is damaged",
            field, "move the whole state folder aside")


def test_a_pointer_is_refused_as_a_folder_or_missing_but_never_deleted(
        fed: dict[str, Path]) -> None:
    def as_folder(state: Path) -> None:
        (state / "CURRENT").unlink()
        (state / "CURRENT").mkdir()

    _attack(fed, as_folder, "CURRENT: state pointer is not a regular file", "restore it")
    shutil.rmtree(fed["state"] / "CURRENT")
    _attack(fed, lambda s: None, "CURRENT: missing, but", "holds 1 round(s)", "restore it")


def test_a_dangling_lock_link_creates_nothing_outside(fed: dict[str, Path]) -> None:
    target = fed["other"] / "created-by-lock"

    def link(state: Path) -> None:
        (state / "LOCK").unlink()
        (state / "LOCK").symlink_to(target)

    _attack(fed, link, "LOCK: cannot lock the state folder (it is a link)")
    assert not target.exists()


def test_a_refused_ingest_creates_no_state_folder(fed: dict[str, Path]) -> None:
    """A base that is an edge checkpoint is refused after the state folder is locked: the
    new folder (and its parents) is gone again."""
    new = fed["root"] / "new" / "deeper" / "S"
    edge = fed["root"] / "e1.fedrc"
    code, err = _run(_ingest(fed["logs"], edge, new, fed["root"] / "e2.fedrc"))
    assert code == 3 and "is an edge checkpoint" in err
    assert not (fed["root"] / "new").exists()


def test_only_its_own_rounds_are_ever_deleted(fed: dict[str, Path]) -> None:
    """Entries of rounds/ this tool did not write (by name, or by what they hold) survive
    the sweep of unreachable rounds; the round itself runs."""
    rounds = fed["state"] / "rounds"
    (rounds / "my-notes").mkdir()
    (rounds / "my-notes" / "n.txt").write_text("mine")
    lookalike = rounds / "000009-0123456789abcdef"
    lookalike.mkdir()
    (lookalike / "photo.jpg").write_bytes(b"\xff\xd8")
    code, err = _run(_ingest(fed["logs"], fed["g1"], fed["state"], fed["root"] / "e2.fedrc"))
    assert code == 0, err
    assert (rounds / "my-notes" / "n.txt").read_text() == "mine"
    assert (lookalike / "photo.jpg").read_bytes() == b"\xff\xd8"


def test_a_pointer_naming_a_huge_file_does_not_hash_it(fed: dict[str, Path],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """`checkpoint_path` is hashed only when the file has the recorded size: a 4 GiB sparse
    file is never read (the round counts as not published and is redone from the one
    before)."""
    sparse = fed["root"] / "sparse.bin"
    with open(sparse, "wb") as fh:
        fh.truncate(4 << 30)
    # a sha256 the base does not list, so that only the file could prove the round
    _pointer(fed["state"], checkpoint_path=str(sparse), checkpoint_sha256="ab" * 32)
    hashed: list[str] = []
    real = storage.sha256
    monkeypatch.setattr(state_dir.storage, "sha256",
                        lambda loc, *a: hashed.append(str(loc)) or real(loc, *a))
    code, err = _run(_ingest(fed["logs"], fed["g1"], fed["state"], fed["root"] / "e2.fedrc"))
    assert code == 0, err
    assert str(sparse) not in hashed
    assert hashed  # the sha256 pass runs where it is due (the base, the logs)


def _legacy(state: Path) -> None:
    """CURRENT as versions before checkpoint sizes were recorded wrote it."""
    doc = json.loads((state / "CURRENT").read_text())
    del doc["checkpoint_bytes"]
    (state / "CURRENT").write_text(json.dumps(doc, indent=1))


def test_a_pointer_from_before_sizes_were_recorded_is_still_read(
        fed: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """A folder an earlier version left (a resumable simulation's, say) goes on: its round
    is found complete and the next one runs; a 4 GiB file named by such a pointer is not
    hashed (at most 4x the base's size plus a header could be an edge checkpoint)."""
    _legacy(fed["state"])
    code, err = _run(_ingest(fed["logs"], fed["g1"], fed["state"], fed["root"] / "e2.fedrc"))
    assert code == 0, err
    assert json.loads((fed["state"] / "CURRENT").read_text())["round"] == 2
    sparse = fed["root"] / "sparse.bin"
    with open(sparse, "wb") as fh:
        fh.truncate(4 << 30)
    _legacy(fed["state"])
    _pointer(fed["state"], checkpoint_path=str(sparse), checkpoint_sha256="ab" * 32)
    hashed: list[str] = []
    real = storage.sha256
    monkeypatch.setattr(state_dir.storage, "sha256",
                        lambda loc, *a: hashed.append(str(loc)) or real(loc, *a))
    g2 = fed["root"] / "g2.fedrc"
    assert main(["merge", str(fed["root"] / "e2.fedrc"), "--base", str(fed["g1"]), "--out",
                 str(g2)]) == 0
    code, err = _run(_ingest(fed["logs"], g2, fed["state"], fed["root"] / "e3.fedrc"))
    assert code == 0, err
    assert str(sparse) not in hashed
