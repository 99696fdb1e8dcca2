"""A federation that runs itself (formats/federation.md), as separate OS processes on a local
folder and on moto's S3 server: a cloud and three edges for three rounds, with an edge
offline in round 2, a tampered checkpoint, a late contribution and two instances of one
edge racing. The expected global comes from the same rounds run by hand with `fedrc
ingest` and `fedrc merge` on the same participating edges, never from the runners."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import safetensors.torch
import torch

from fedrc_edge.cli import main
from fedrc_edge.cloud.runner import CloudOptions, cloud_step, start_federation
from fedrc_edge.errors import FedrcError
from fedrc_edge.formats.checkpoint import load_all
from fedrc_edge.formats.federation import (
    Layout,
    Rules,
    current_round,
    read_manifest,
    read_round,
)
from fedrc_edge.formats.signing import load_signing_key

from .s3_server import CREDENTIALS, S3Server, requests_in, s3_server

ROOT = Path(__file__).resolve().parents[1]
EDGES = ("A", "B", "C")
SIZE = "32x32"
TRAIN = ["--local-steps", "1"]


def _ok(args: list[str]) -> None:
    assert main(args) == 0, args


@pytest.fixture(scope="module")
def by_hand(tmp_path_factory: pytest.TempPathFactory, example_logs: Path
            ) -> dict[str, torch.Tensor]:
    """The three rounds by hand: round 1 A, B, C; round 2 A alone (C offline, B's refused);
    round 3 A, B, C. Returns the round-3 global's tensors."""
    d = tmp_path_factory.mktemp("by-hand")
    g = d / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", SIZE, "--out", str(g)])
    for r, edges in ((1, EDGES), (2, ("A",)), (3, EDGES)):
        outs = []
        for e in edges:
            out = d / f"r{r}-{e}.fedrc"
            _ok(["ingest", str(_logs(example_logs, e)), "--base", str(g), "--edge-id", e,
                 *TRAIN, "--out", str(out), "--stats-cache", str(d / "cache")])
            outs.append(str(out))
        nxt = d / f"g{r}.fedrc"
        _ok(["merge", *outs, "--base", str(g), "--out", str(nxt)])
        g = nxt
    return load_all(g)[1]


def _logs(example_logs: Path, edge: str) -> Path:
    """Edge A trains on city-a's first vehicle, B on city-b, C on city-a's second vehicle
    (no log is claimed by two edges)."""
    return {"A": example_logs / "city-a" / "veh-a1", "B": example_logs / "city-b",
            "C": example_logs / "city-a" / "veh-a2"}[edge]


class Fed:
    """A federation on one kind of store, driven by `fedrc` processes."""

    def __init__(self, root: str, env: dict[str, str], work: Path, keys: Path,
                 logs: Path, requests: Callable[[], list[str]] | None = None) -> None:
        self.root, self.env, self.work, self.keys, self.logs = root, env, work, keys, logs
        self.requests = requests  # the store's requests so far (S3: moto's log)
        self.idle: dict[str, list[str]] = {}

    def idle_poll(self, name: str, step: Callable[[], dict[str, Any]], action: str) -> None:
        """A poll with nothing to do; with a request log, the requests it made."""
        before = [] if self.requests is None else self.requests()
        assert step()["action"] == action
        if self.requests is not None:
            self.idle[name] = self.requests()[len(before):]

    def popen(self, args: list[str]) -> subprocess.Popen[str]:
        return subprocess.Popen([sys.executable, "-m", "fedrc_edge.cli", *args], cwd=ROOT,
                                env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)

    def run(self, args: list[str]) -> dict[str, Any]:
        p = self.popen(args)
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, (args, err)
        doc: dict[str, Any] = json.loads(out) if out.strip() else {}
        return doc

    def edge_args(self, edge: str) -> list[str]:
        return ["edge", "run", self.root, str(_logs(self.logs, edge)), "--edge-id", edge,
                *TRAIN, "--sign-key", str(self.keys / f"{edge}.key"), "--trusted-keys",
                str(self.keys / "roster.toml"), "--stats-cache", str(self.work / "cache"),
                "--once", "--json"]

    def edge(self, edge: str) -> dict[str, Any]:
        return self.run(self.edge_args(edge))

    def start(self) -> None:
        """A signed round-0 global and `cloud start` (quorum 2, three rounds, the roster)."""
        g0 = self.work / "g0.fedrc"
        _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
             "--input-size", SIZE, "--out", str(g0), "--sign-key",
             str(self.keys / "cloud.key")])
        self.run(["cloud", "start", self.root, "--base", str(g0), "--quorum", "2",
                  "--rounds", "3", "--trusted-keys", str(self.keys / "roster.toml"),
                  "--sign-key", str(self.keys / "cloud.key"), "--json"])

    def cloud(self) -> dict[str, Any]:
        return self.run(["cloud", "run", self.root, "--sign-key",
                         str(self.keys / "cloud.key"), "--once", "--json"])


def _federation(fed: Fed, tamper: Any, late: Any, fetch: Any) -> dict[str, Any]:
    """The scenario; ``tamper(path)`` flips a byte of an object, ``late(base, out)`` writes a
    contribution by hand, ``fetch(path)`` returns a local copy of an object."""
    fed.start()
    # round 1: everyone, B twice at once (only one of them counts)
    first, second = fed.popen(fed.edge_args("B")), fed.popen(fed.edge_args("B"))
    raced = []
    for p in (first, second):
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
        raced.append(json.loads(out)["action"])
    assert sorted(raced) == ["contributed", "nothing-to-do"]
    assert fed.edge("A")["action"] == "contributed"
    assert fed.edge("C")["action"] == "contributed"
    fed.idle_poll("edge", lambda: fed.edge("C"), "nothing-to-do")
    assert fed.cloud()["action"] == "closed"
    # round 2: C offline; B's checkpoint tampered after it was published
    assert fed.edge("A")["action"] == "contributed"
    fed.idle_poll("cloud", fed.cloud, "waiting")  # 1 of 2 in
    tamper(fed.edge("B")["path"])
    closed = fed.cloud()
    assert closed["action"] == "closed" and closed["round"] == 2
    late(*_sealed_paths(fed, 1, "C"))
    # round 3: everyone again, from round 2's global; then the federation has ended
    for e in EDGES:
        assert fed.edge(e)["action"] == "contributed"
    assert fed.cloud()["round"] == 3
    assert fed.edge("A")["action"] == "federation-ended"
    assert fed.cloud()["action"] == "federation-ended"
    status = fed.run(["status", fed.root, "--json"])
    final = read_round(Layout(fed.root), read_manifest(Layout(fed.root)), 3).global_
    assert final is not None
    return {"status": status, "final": fetch(str(final.loc)), "idle": fed.idle}


def _sealed_paths(fed: Fed, r: int, edge: str) -> tuple[str, str]:
    """Round r's global, and where ``edge`` (with its own key) puts its contribution to
    round r + 1: the names no other party can compute."""
    layout = Layout(fed.root)
    manifest = read_manifest(layout)
    found = read_round(layout, manifest, r).global_
    assert found is not None
    seal = manifest.seal_for(load_signing_key(fed.keys / f"{edge}.key"), r + 1,
                             "contribution", edge)
    return str(found.loc), str(layout.contribution_path(r + 1, edge, seal))


def _check(result: dict[str, Any], by_hand: dict[str, torch.Tensor]) -> None:
    status = result["status"]
    assert status["round"] == 3 and status["ended"]
    by_round = {rd["round"]: {e["id"]: e for e in rd["edges"]} for rd in status["rounds"]}
    assert [rd["round"] for rd in status["rounds"]] == [0, 1, 2, 3]
    assert {i: e["status"] for i, e in by_round[1].items()} == dict.fromkeys(EDGES, "merged")
    assert {i: e["status"] for i, e in by_round[2].items()} == {
        "A": "merged", "B": "refused", "C": "late"}
    assert by_round[2]["B"]["kind"] == "bad-signature"
    assert by_round[2]["A"]["weight"] == 1.0
    assert {i: e["status"] for i, e in by_round[3].items()} == dict.fromkeys(EDGES, "merged")
    assert abs(sum(e["weight"] for e in by_round[3].values()) - 1.0) < 1e-12
    final = safetensors.torch.load_file(str(result["final"]))
    for k, t in by_hand.items():
        assert torch.equal(final[k], t), k


def test_a_federation_on_a_local_folder(tmp_path: Path, keys: Path, example_logs: Path,
                                        by_hand: dict[str, torch.Tensor]) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    fed = Fed(str(tmp_path / "fed"), env, tmp_path, keys, example_logs)

    def tamper(path: str) -> None:
        data = bytearray(Path(path).read_bytes())
        data[len(data) // 2] ^= 0xFF
        Path(path).write_bytes(bytes(data))

    def late(base: str, out: str) -> None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        _ok(["ingest", str(_logs(example_logs, "C")), "--base", base, "--edge-id", "C",
             *TRAIN, "--sign-key", str(keys / "C.key"), "--out", out])

    result = _federation(fed, tamper, late, Path)
    _check(result, by_hand)
    rounds = tmp_path / "fed" / "rounds"
    assert sorted(p.parent.name for p in rounds.rglob("global.*.fedrc")) == [
        f"{r:06d}" for r in range(4)]
    assert not list((tmp_path / "fed").rglob("*.tmp"))


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[S3Server, Path]]:
    pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    log = tmp_path_factory.mktemp("moto") / "requests.log"
    with s3_server(log) as srv:
        srv.client().create_bucket(Bucket="fed")
        yield srv, log


def test_a_federation_on_s3(tmp_path: Path, keys: Path, example_logs: Path,
                            store: tuple[S3Server, Path], by_hand: dict[str, torch.Tensor],
                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The same federation through a bucket; an idle poll of an edge (it has contributed)
    and of the cloud (the quorum is not in) each costs at most 3 requests, counted in the
    S3 server's own log."""
    server, log = store
    for k, v in {**CREDENTIALS, "AWS_ENDPOINT_URL": server.endpoint}.items():
        monkeypatch.setenv(k, v)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    fed = Fed("s3://fed/run", env, tmp_path, keys, example_logs, lambda: requests_in(log))
    c = server.client()

    def key_of(url: str) -> str:
        return url.removeprefix("s3://fed/")

    def tamper(url: str) -> None:
        data = bytearray(c.get_object(Bucket="fed", Key=key_of(url))["Body"].read())
        data[len(data) // 2] ^= 0xFF
        c.put_object(Bucket="fed", Key=key_of(url), Body=bytes(data))

    def late(base: str, out: str) -> None:
        _ok(["ingest", str(_logs(example_logs, "C")), "--base", base, "--edge-id", "C",
             *TRAIN, "--sign-key", str(keys / "C.key"), "--out", out])

    def fetch(url: str) -> Path:
        local = tmp_path / "fetched.fedrc"
        c.download_file("fed", key_of(url), str(local))
        return local

    result = _federation(fed, tamper, late, fetch)
    _check(result, by_hand)
    print(f"idle polls: {result['idle']}")
    assert 0 < len(result["idle"]["edge"]) <= 3, result["idle"]
    assert 0 < len(result["idle"]["cloud"]) <= 3, result["idle"]
    keys_in = sorted(o["Key"] for o in c.list_objects_v2(Bucket="fed")["Contents"])
    assert [k.split("/")[2] for k in keys_in if k.split("/")[-1].startswith("global.")] == [
        f"{r:06d}" for r in range(4)]
    assert not c.list_multipart_uploads(Bucket="fed").get("Uploads")


def _started(tmp_path: Path, rules: Rules, clock: float = 1000.0) -> tuple[Path, Path]:
    g0 = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", SIZE, "--out", str(g0)])
    fed = tmp_path / "fed"
    start_federation(fed, g0, rules, clock=lambda: clock)
    return fed, g0


def test_deadline_closes_with_what_arrived_on_the_cloud_clock(tmp_path: Path,
                                                              example_logs: Path) -> None:
    """Quorum 3, deadline 60 s, at least 1 edge: one edge in; nothing closes before the
    deadline (the cloud's clock, from when round 0 closed), the round closes at it."""
    fed, _ = _started(tmp_path, Rules(quorum=3, min_edges=1, deadline_s=60.0), clock=1000.0)
    _ok(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A", *TRAIN,
         "--once", "--stats-cache", str(tmp_path / "cache")])
    early = cloud_step(fed, CloudOptions(), clock=lambda: 1059.9)
    assert early.action == "waiting" and "1 of 3" in early.message
    late = cloud_step(fed, CloudOptions(), clock=lambda: 1060.0)
    assert late.action == "closed" and late.record is not None
    assert late.record.closed_by == "deadline"
    assert [e.id for e in late.record.edges] == ["A"]
    assert current_round(Layout(fed), read_manifest(Layout(fed))).round == 1


def test_min_edges_holds_a_round_at_its_deadline(tmp_path: Path, example_logs: Path) -> None:
    fed, _ = _started(tmp_path, Rules(quorum=3, min_edges=2, deadline_s=1.0))
    _ok(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A", *TRAIN,
         "--once"])
    assert cloud_step(fed, CloudOptions(), clock=lambda: 1e9).action == "waiting"


def test_start_refuses_an_existing_federation_and_completes_an_interrupted_one(
        tmp_path: Path) -> None:
    fed, g0 = _started(tmp_path, Rules(quorum=2))
    with pytest.raises(FedrcError, match="a federation exists there already"):
        start_federation(fed, g0, Rules(quorum=2))
    (fed / "manifest.json").unlink()  # as if killed before the manifest, its last write
    start_federation(fed, g0, Rules(quorum=2))
    other = tmp_path / "other.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", SIZE, "--seed", "1", "--out", str(other)])
    (fed / "manifest.json").unlink()
    with pytest.raises(FedrcError, match="another base"):
        start_federation(fed, other, Rules(quorum=2))


def test_an_edge_refuses_a_manifest_not_signed_by_the_cloud(tmp_path: Path, keys: Path,
                                                            example_logs: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    g0 = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", SIZE, "--out", str(g0), "--sign-key", str(keys / "A.key")])
    fed = tmp_path / "fed"
    imposter = keys / "imposter.toml"  # a roster that gives edge A's key as the cloud's
    imposter.write_text('cloud = "A.pub"\nB = "B.pub"\nC = "C.pub"\n')
    _ok(["cloud", "start", str(fed), "--base", str(g0), "--sign-key", str(keys / "A.key"),
         "--trusted-keys", str(imposter)])
    capsys.readouterr()
    assert main(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A",
                 "--trusted-keys", str(keys / "roster.toml"), "--once"]) == 3
    assert "claims id 'cloud' but is signed with the key of 'A'" in capsys.readouterr().err
    manifest = json.loads((fed / "manifest.json").read_text())
    manifest["rules"]["quorum"] = 1  # a changed rule breaks the signature
    (fed / "manifest.json").write_text(json.dumps(manifest))
    assert main(["status", str(fed)]) == 0  # a report reads it anyway
    assert main(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A",
                 "--once"]) == 3
    assert "signature check failed" in capsys.readouterr().err


def _poller(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "fedrc_edge.cli", *args], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(p: subprocess.Popen[str], text: str) -> str:
    """stderr lines until one holds ``text``."""
    assert p.stderr is not None
    seen = ""
    while text not in seen:
        line = p.stderr.readline()
        assert line, seen
        seen += line
    return seen


def test_sigterm_stops_a_poller_cleanly(tmp_path: Path, example_logs: Path) -> None:
    """SIGTERM while an edge runner sleeps between polls, and while it trains: exit 143
    with one line, no contribution half-written, no temp file; the next run resumes."""
    fed, _ = _started(tmp_path, Rules(quorum=2))
    edge = ["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A",
            "--local-steps", "200", "--stats-cache", str(tmp_path / "cache"),
            "--interval", "3600"]
    p = _poller(edge)
    _wait_for(p, "training from")  # the vehicles are training now
    p.send_signal(15)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 143 and "stopped: SIGTERM" in err, err
    assert not (fed / "rounds" / "000001" / "edges" / "A.fedrc").exists()
    assert not [q for q in fed.rglob("*") if q.name.endswith(".tmp")]
    _ok(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A",
         *TRAIN, "--stats-cache", str(tmp_path / "cache"), "--once"])
    p = _poller(edge)
    _wait_for(p, "nothing-to-do")  # now asleep until the next poll
    p.send_signal(15)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 143 and "stopped: SIGTERM" in err, err
    cloud = _poller(["cloud", "run", str(fed), "--interval", "3600"])
    _wait_for(cloud, "waiting")
    cloud.send_signal(15)
    _, err = cloud.communicate(timeout=60)
    assert cloud.returncode == 143, err


def test_two_cloud_runs_at_once_publish_one_global(tmp_path: Path, example_logs: Path
                                                   ) -> None:
    """Two `cloud run --once` started together on a round whose quorum is in: one global,
    one record, both exit 0, and the global is the merge of the two contributions."""
    fed, _ = _started(tmp_path, Rules(quorum=2))
    for edge, logs in (("A", "city-a"), ("B", "city-b")):
        _ok(["edge", "run", str(fed), str(example_logs / logs), "--edge-id", edge, *TRAIN,
             "--once", "--stats-cache", str(tmp_path / "cache")])
    runs = [_poller(["cloud", "run", str(fed), "--once", "--json"]) for _ in range(2)]
    actions = []
    for p in runs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        actions.append(json.loads(out)["action"])
    assert "closed" in actions
    r1 = fed / "rounds" / "000001"
    assert sorted(q.name for q in r1.iterdir()) == ["edges", "global.fedrc", "record.json"]
    record = json.loads((r1 / "record.json").read_text())
    assert sorted((e["id"], e["status"]) for e in record["edges"]) == [
        ("A", "merged"), ("B", "merged")]
    assert record["global_sha256"] == hashlib.sha256((r1 / "global.fedrc").read_bytes()
                                                     ).hexdigest()


def test_eval_logs_put_the_new_globals_metrics_in_the_record(tmp_path: Path,
                                                             example_logs: Path) -> None:
    """`cloud start --eval-logs`: each round's record holds the new global's metrics, the
    ones `fedrc evaluate` prints for it."""
    g0 = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", SIZE, "--out", str(g0)])
    fed = tmp_path / "fed"
    _ok(["cloud", "start", str(fed), "--base", str(g0), "--quorum", "1", "--eval-logs",
         str(example_logs / "test")])
    cfg = tmp_path / "edge.toml"  # edge run takes --config as ingest does
    cfg.write_text(f'edge_id = "A"\nlocal_steps = 1\nstats_cache = "{tmp_path / "cache"}"\n')
    _ok(["edge", "run", str(fed), str(example_logs / "city-a"), "--config", str(cfg),
         "--once"])
    assert (fed / "rounds" / "000001" / "edges" / "A" / "contribution.fedrc").is_file()
    _ok(["cloud", "run", str(fed), "--once"])
    record = json.loads((fed / "rounds" / "000001" / "record.json").read_text())
    out = subprocess.run([sys.executable, "-m", "fedrc_edge.cli", "evaluate",
                          str(fed / "rounds" / "000001" / "global.fedrc"),
                          str(example_logs / "test"), "--json"], capture_output=True,
                         text=True, check=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    scores = json.loads(out.stdout)
    assert record["metrics"]["frames"] == scores["frames"]
    for definition in ("paper", "dataset"):
        assert record["metrics"][definition]["mIoU"] == scores[definition]["mIoU"]


def test_a_federation_merges_with_the_robust_rule_of_its_manifest(tmp_path: Path,
                                                                  example_logs: Path) -> None:
    """`cloud start --robust median`: the manifest carries the rule and every round's
    merge applies it (recorded in the global's screening record)."""
    g0 = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", SIZE, "--out", str(g0)])
    fed = tmp_path / "fed"
    _ok(["cloud", "start", str(fed), "--base", str(g0), "--quorum", "2", "--robust",
         "trimmed-mean", "--trim-beta", "0.25"])
    manifest = json.loads((fed / "manifest.json").read_text())
    assert manifest["rules"]["robust"] == {"rule": "trimmed-mean", "trim_beta": 0.25}
    for edge in ("A", "B"):
        _ok(["edge", "run", str(fed), str(example_logs / ("city-a" if edge == "A" else
                                                          "city-b")),
             "--edge-id", edge, "--local-steps", "1", "--stats-cache",
             str(tmp_path / "cache"), "--once"])
    _ok(["cloud", "run", str(fed), "--once"])
    _, _ = load_all(fed / "rounds" / "000001" / "global.fedrc")
    from fedrc_edge.formats.checkpoint import read_header

    rec = read_header(fed / "rounds" / "000001" / "global.fedrc").screening
    assert rec is not None and rec.robust == {"rule": "trimmed-mean", "trim_beta": 0.25}
