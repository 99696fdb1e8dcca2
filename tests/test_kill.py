"""SIGKILL `ingest` and `merge` at random points (FEDRC_KILL_TRIALS each, 30 by default):
`--out` is absent or whole, the next run leaves no temp file, and the state folder holds
exactly what the last completed round wrote (compared with an uninterrupted run)."""

from __future__ import annotations

import json
import os
import random
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from fedrc_edge.cli import main
from fedrc_edge.files.atomic import sha256_file
from fedrc_edge.formats.checkpoint import load_all, open_checkpoint
from fedrc_edge.formats.safetensors_io import SafetensorsFile

from .killing import ForkServer

TRIALS = int(os.environ.get("FEDRC_KILL_TRIALS", "30"))


@pytest.fixture(scope="module")
def server() -> Iterator[ForkServer]:
    s = ForkServer()
    yield s
    s.close()


def _state(root: Path) -> dict[str, torch.Tensor]:
    """The state a next round would read, by the rule of formats/strategies.md: the pointer's
    folder if its checkpoint was published, else the folder before it."""
    ptr = json.loads((root / "CURRENT").read_text())
    ck = Path(ptr["checkpoint_path"])
    done = ck.is_file() and sha256_file(ck) == ptr["checkpoint_sha256"]
    folder = root / (ptr["folder"] if done else ptr["previous"])
    out = {}
    for p in sorted(folder.glob("*.safetensors")):
        with SafetensorsFile(p) as f:
            out.update({f"{p.name}/{k}": v for k, v in f.iter_tensors()})
    return out


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _temps(*folders: Path) -> list[Path]:
    return [p for f in folders for p in f.rglob("*.tmp")]


def _kill_times(rng: random.Random, duration: float, outcomes: dict[str, int]
                ) -> Iterator[float]:
    """Half uniform over the whole run, half over its last 40% (where files are written);
    then, while fewer than a third of the kills landed before publishing (a loaded machine
    runs slower than the reference run was), up to as many again from its first 30%: the
    coverage does not depend on how fast this machine is today."""
    for i in range(TRIALS):
        yield rng.uniform(0, duration) if i % 2 else rng.uniform(0.6 * duration, duration)
    for _ in range(TRIALS):
        if outcomes["killed before publishing"] >= TRIALS // 3:
            return
        yield rng.uniform(0, 0.3 * duration)


def test_killed_ingest_leaves_the_last_completed_round(tmp_path: Path, example_logs: Path,
                                                       server: ForkServer) -> None:
    g0, e1, g1 = tmp_path / "g0.fedrc", tmp_path / "e1.fedrc", tmp_path / "g1.fedrc"
    s0 = tmp_path / "state-r1"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--strategy", "scaffold", "--input-size", "32x32", "--out", str(g0)]) == 0

    def ingest(base: Path, state: Path, out: Path) -> list[str]:
        return ["ingest", str(example_logs / "city-a"), "--base", str(base), "--edge-id",
                "city-a", "--local-steps", "2", "--state-dir", str(state), "--out", str(out),
                "--stats-cache", str(tmp_path / "cache")]

    assert main(ingest(g0, s0, e1)) == 0
    assert main(["merge", str(e1), "--base", str(g0), "--out", str(g1)]) == 0
    round1 = _state(s0)
    ref_state, ref_out = tmp_path / "state-ref", tmp_path / "ref" / "e2.fedrc"
    ref_out.parent.mkdir()
    shutil.copytree(s0, ref_state)
    run = server.run(ingest(g1, ref_state, ref_out))
    assert run["code"] == 0
    round2, (_, ref_tensors) = _state(ref_state), load_all(ref_out)
    assert not _equal(round1, round2)

    rng = random.Random(10)
    outcomes = {"killed before publishing": 0, "killed after publishing": 0, "finished": 0}
    for i, delay in enumerate(_kill_times(rng, run["seconds"], outcomes)):
        state, out = tmp_path / f"state-{i}", tmp_path / f"t{i}" / "e2.fedrc"
        out.parent.mkdir()
        shutil.copytree(s0, state)
        res = server.run(ingest(g1, state, out), kill_after=delay)
        if out.exists():  # whole, and the round it finished is the state's newest
            with open_checkpoint(out) as ck:
                ck.hash_and_verify()
            assert _equal(load_all(out)[1], ref_tensors)
            assert _equal(_state(state), round2)
            assert not [t for t in _temps(out.parent) if t.name.startswith(".e2.fedrc.")]
            outcomes["killed after publishing" if res["killed"] else "finished"] += 1
            continue
        assert res["killed"]
        outcomes["killed before publishing"] += 1
        assert _equal(_state(state), round1)  # the round never happened
        assert server.run(ingest(g1, state, out))["code"] == 0  # so it runs again, whole
        assert _equal(load_all(out)[1], ref_tensors) and _equal(_state(state), round2)
        assert _temps(out.parent, state) == []
        assert len(list((state / "rounds").iterdir())) == 2  # newest and previous only
    print(f"ingest kills: {outcomes}")
    assert outcomes["killed before publishing"] >= TRIALS // 3


def test_killed_merge_leaves_no_partial_output(tmp_path: Path, example_logs: Path,
                                               server: ForkServer) -> None:
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    edges = []
    for city in ("city-a", "city-b"):
        edges.append(tmp_path / f"{city}.fedrc")
        assert main(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", city,
                     "--local-steps", "1", "--out", str(edges[-1])]) == 0
    merge = ["merge", *map(str, edges), "--base", str(g0), "--out"]
    ref = tmp_path / "ref.fedrc"
    run = server.run([*merge, str(ref)])
    assert run["code"] == 0
    _, ref_tensors = load_all(ref)
    rng = random.Random(11)
    outcomes = {"killed before publishing": 0, "killed after publishing": 0, "finished": 0}
    for i, delay in enumerate(_kill_times(rng, run["seconds"], outcomes)):
        out = tmp_path / f"m{i}" / "g1.fedrc"
        out.parent.mkdir()
        res = server.run([*merge, str(out)], kill_after=delay)
        if out.exists():
            assert _equal(load_all(out)[1], ref_tensors)
            outcomes["killed after publishing" if res["killed"] else "finished"] += 1
        else:
            assert res["killed"]
            outcomes["killed before publishing"] += 1
            assert server.run([*merge, str(out)])["code"] == 0
            assert _equal(load_all(out)[1], ref_tensors)
        assert _temps(out.parent) == []
    print(f"merge kills: {outcomes}")
    assert outcomes["killed before publishing"] >= TRIALS // 3
