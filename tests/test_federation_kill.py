"""SIGKILL `cloud run` and `edge run` at random points (FEDRC_FED_KILL_TRIALS each, 20 by
default) and run them again: the round's global (or the edge's contribution) equals an
uninterrupted run's bit for bit, no round has two globals, no edge is counted twice, and no
temp file is left behind after the next run."""

from __future__ import annotations

import fcntl
import json
import os
import random
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.files import storage
from fedrc_edge.formats.checkpoint import load_all

from .killing import ForkServer
from .test_kill import _equal

TRIALS = int(os.environ.get("FEDRC_FED_KILL_TRIALS", "20"))


@pytest.fixture(scope="module")
def server() -> Iterator[ForkServer]:
    s = ForkServer()
    yield s
    s.close()


def _ok(args: list[str]) -> None:
    assert main(args) == 0, args


@pytest.fixture(scope="module")
def started(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A federation at round 0 (quorum 2, three rounds)."""
    d = tmp_path_factory.mktemp("started")
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", "32x32", "--out", str(d / "g0.fedrc")])
    _ok(["cloud", "start", str(d / "fed"), "--base", str(d / "g0.fedrc"), "--quorum", "2",
         "--rounds", "3"])
    return d / "fed"


def _kill_times(rng: random.Random, duration: float) -> Iterator[float]:
    """Uniform over the run and half as long again (a loaded machine runs slower than the
    reference run), half of them in its last 40% and after, where the files are written."""
    for i in range(TRIALS):
        yield rng.uniform(0, 1.5 * duration) if i % 2 else rng.uniform(0.6 * duration,
                                                                         1.5 * duration)


def _edge(fed: Path, logs: Path, edge: str, cache: Path) -> list[str]:
    return ["edge", "run", str(fed), str(logs), "--edge-id", edge, "--local-steps", "2",
            "--stats-cache", str(cache), "--once"]


def _leftovers(fed: Path) -> list[Path]:
    return [p for p in fed.rglob("*") if p.name.endswith(".tmp")]


def test_killed_edge_run_contributes_once_and_whole(tmp_path: Path, started: Path,
                                                    example_logs: Path,
                                                    server: ForkServer) -> None:
    cache = tmp_path / "cache"
    ref = tmp_path / "ref"
    shutil.copytree(started, ref)
    run = server.run(_edge(ref, example_logs / "city-a", "A", cache))
    assert run["code"] == 0
    mine = Path("rounds/000001/edges/A/contribution.fedrc")
    ref_tensors = load_all(ref / mine)[1]
    rng = random.Random(19)
    outcomes = {"killed before publishing": 0, "killed after publishing": 0, "finished": 0}
    for i, after in enumerate(_kill_times(rng, run["seconds"])):
        fed = tmp_path / f"trial-{i}"
        shutil.copytree(started, fed)
        killed = server.run(_edge(fed, example_logs / "city-a", "A", cache), kill_after=after)
        before = (fed / mine).is_file()
        outcomes["finished" if not killed["killed"] else
                 "killed after publishing" if before else "killed before publishing"] += 1
        again = server.run(_edge(fed, example_logs / "city-a", "A", cache))
        assert again["code"] == 0
        assert [p.name for p in (fed / mine).parent.iterdir()] == ["contribution.fedrc"]
        assert _equal(load_all(fed / mine)[1], ref_tensors), after
        assert not _leftovers(fed), _leftovers(fed)
        shutil.rmtree(fed)
    print(f"edge run kills: {outcomes}")
    assert outcomes["killed before publishing"] >= 1, outcomes


def test_killed_cloud_run_publishes_one_global(tmp_path: Path, started: Path,
                                               example_logs: Path, server: ForkServer
                                               ) -> None:
    cache = tmp_path / "cache"
    ready = tmp_path / "ready"
    shutil.copytree(started, ready)
    for edge, logs in (("A", "city-a"), ("B", "city-b")):
        _ok(_edge(ready, example_logs / logs, edge, cache))
    ref = tmp_path / "ref"
    shutil.copytree(ready, ref)
    cloud = ["cloud", "run", "--once"]
    run = server.run([*cloud[:2], str(ref), *cloud[2:]])
    assert run["code"] == 0
    g1 = Path("rounds/000001/global.fedrc")
    ref_tensors = load_all(ref / g1)[1]
    rng = random.Random(1919)
    outcomes = {"killed before publishing": 0, "killed after publishing": 0, "finished": 0}
    for i, after in enumerate(_kill_times(rng, run["seconds"])):
        fed = tmp_path / f"trial-{i}"
        shutil.copytree(ready, fed)
        killed = server.run([*cloud[:2], str(fed), *cloud[2:]], kill_after=after)
        published = (fed / g1).is_file()
        outcomes["finished" if not killed["killed"] else
                 "killed after publishing" if published else "killed before publishing"] += 1
        assert server.run([*cloud[:2], str(fed), *cloud[2:]])["code"] == 0
        assert _equal(load_all(fed / g1)[1], ref_tensors), after
        assert sorted(p.name for p in (fed / g1).parent.iterdir()) == [
            "edges", "global.fedrc", "record.json"]
        record = json.loads((fed / "rounds/000001/record.json").read_text())
        assert sorted((e["id"], e["status"]) for e in record["edges"]) == [
            ("A", "merged"), ("B", "merged")]
        assert json.loads((fed / "CURRENT").read_text())["round"] == 1
        assert not (fed / "rounds/000002").exists() or not list(
            (fed / "rounds/000002").rglob("global.fedrc"))
        assert not _leftovers(fed), _leftovers(fed)
        shutil.rmtree(fed)
    print(f"cloud run kills: {outcomes}")
    assert outcomes["killed before publishing"] >= 1, outcomes


def _killed_after_linking(published: Path) -> Path:
    """What a writer SIGKILLed between linking its temp file into place and removing it
    leaves: a second name of the published file, unlocked (the process is gone)."""
    temp = published.parent / f".{published.name}.k1ll3d00.tmp"
    os.link(published, temp)
    return temp


@pytest.mark.parametrize("killed_after", ["global", "record"])
def test_a_cloud_killed_after_publishing_leaves_no_temp_after_the_next_run(
        tmp_path: Path, started: Path, example_logs: Path, killed_after: str) -> None:
    """Killed after linking the global (no record yet, ``CURRENT`` unmoved) or the record
    (``CURRENT`` unmoved): the next run finishes the round and removes the temp file."""
    ready = tmp_path / "ready"
    shutil.copytree(started, ready)
    for edge, logs in (("A", "city-a"), ("B", "city-b")):
        _ok(_edge(ready, example_logs / logs, edge, tmp_path / "cache"))
    fed = tmp_path / "fed"
    shutil.copytree(ready, fed)
    _ok(["cloud", "run", str(fed), "--once"])
    r1 = fed / "rounds/000001"
    published = (r1 / "global.fedrc").read_bytes()
    temp = _killed_after_linking(r1 / {"global": "global.fedrc",
                                       "record": "record.json"}[killed_after])
    if killed_after == "global":
        (r1 / "record.json").unlink()
    shutil.copy(ready / "CURRENT", fed / "CURRENT")
    _ok(["cloud", "run", str(fed), "--once"])
    assert not temp.exists() and not _leftovers(fed), _leftovers(fed)
    assert (r1 / "global.fedrc").read_bytes() == published
    assert json.loads((fed / "CURRENT").read_text())["round"] == 1
    assert sorted(p.name for p in r1.iterdir()) == ["edges", "global.fedrc", "record.json"]


def test_an_edge_killed_after_publishing_leaves_no_temp_after_the_next_run(
        tmp_path: Path, started: Path, example_logs: Path) -> None:
    fed = tmp_path / "fed"
    shutil.copytree(started, fed)
    run = _edge(fed, example_logs / "city-a", "A", tmp_path / "cache")
    _ok(run)
    mine = fed / "rounds/000001/edges/A/contribution.fedrc"
    temp = _killed_after_linking(mine)
    _ok(run)
    assert not temp.exists() and not _leftovers(fed), _leftovers(fed)
    assert [p.name for p in mine.parent.iterdir()] == ["contribution.fedrc"]


def test_a_create_only_write_that_finds_its_file_sweeps_only_dead_writers_temps(
        tmp_path: Path) -> None:
    """A refusal object is named by its content, so the cloud redoing a killed step writes
    it again and finds it there: that attempt removes the dead writer's temp file, and
    leaves a live writer's (it holds the temp file's lock) alone."""
    path = tmp_path / "refused.0123456789abcdef.json"
    path.write_bytes(b"{}")
    dead = _killed_after_linking(path)
    live = tmp_path / f".{path.name}.l1ve0000.tmp"
    live.write_bytes(b"{")
    with open(live, "rb") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert storage.create_only(path, b"{}") is False
        assert not dead.exists() and live.exists()
    assert path.read_bytes() == b"{}"
