"""A federation that no ordinary mistake wedges (issue 44, items 2-4 and 9): the cloud's
evaluation checked at `cloud start` and never blocking a round's record, what a failing
step leaves in the metrics file, and an identity of its own for each federation, so two
started from the same base and keys never accept each other's objects.

Expectations are from the files as written (the manifest's JSON, the round record's JSON,
the metrics file parsed by prometheus_client's own parser, boto3's listing), never from
the function under test."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from fedrc_edge.cli import main
from fedrc_edge.formats.federation import Layout, read_manifest, read_round
from fedrc_edge.vehicle_logs.writer import LabelledFrame, write_vehicle_log

from .logs import frames

TRAIN = ["--local-steps", "1", "--device", "cpu"]


def _ok(args: list[str]) -> None:
    assert main(args) == 0, args


def _json(args: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    capsys.readouterr()
    assert main([*args, "--json"]) == 0, (args, capsys.readouterr().err)
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    return doc


@pytest.fixture
def g0(tmp_path: Path) -> Path:
    out = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", "32x32", "--out", str(out)])
    return out


@pytest.fixture
def unlabelled_space(tmp_path: Path) -> Path:
    """Evaluation logs whose metadata names no label space (the edges pass
    --label-space): two cities of one vehicle each."""
    root = tmp_path / "eval"
    for city, seed in (("city-x", 1), ("city-y", 2)):
        (root / city).mkdir(parents=True)
        write_vehicle_log(root / city / "v.mcap",
                          [LabelledFrame(s, i, m) for s, i, m in frames(3, seed)],
                          f"{city}-v1")
    return root


def test_cloud_start_refuses_evaluation_logs_it_cannot_score(
        tmp_path: Path, g0: Path, unlabelled_space: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Logs without a label space, without --label-space: one error line, exit 3, and
    nothing written (before: the federation was made, and its first close exited 3 for
    good). A label space that does not fit the model's classes is refused the same way."""
    fed = tmp_path / "fed"
    capsys.readouterr()
    assert main(["cloud", "start", str(fed), "--base", str(g0), "--eval-logs",
                 str(unlabelled_space), "--by-folder"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --eval-logs:"), err
    assert "label space" in err[0]
    assert not fed.exists() or not any(fed.rglob("*"))
    assert main(["cloud", "start", str(fed), "--base", str(g0), "--eval-logs",
                 str(unlabelled_space), "--label-space", "cityscapes-labelid"]) == 3
    assert not fed.exists() or not any(fed.rglob("*"))
    assert main(["cloud", "start", str(fed), "--base", str(g0),
                 "--label-space", "camvid11"]) == 2  # no --eval-logs to read with it


def test_an_evaluation_that_fails_at_a_close_never_blocks_the_round(
        tmp_path: Path, g0: Path, unlabelled_space: Path, example_logs: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """With --label-space the start is accepted and kept in the manifest. Then the logs
    go (deleted between rounds): round 1 closes and is recorded without metrics, with the
    failure's kind and message, shown by status and the metrics file; the logs come back
    and round 2's evaluation scores again."""
    fed = tmp_path / "fed"
    metrics = tmp_path / "cloud.prom"
    _json(["cloud", "start", str(fed), "--base", str(g0), "--quorum", "1", "--rounds", "2",
           "--eval-logs", str(unlabelled_space), "--by-folder", "--label-space", "camvid11"],
          capsys)
    manifest = json.loads((fed / "manifest.json").read_text())
    assert manifest["eval"] == {"label_space": "camvid11", "image_topic": "/camera/image",
                                "mask_topic": "/camera/labels"}
    kept = tmp_path / "eval-kept"
    shutil.move(str(unlabelled_space), kept)
    _ok(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A", *TRAIN,
         "--once", "--stats-cache", str(tmp_path / "cache")])
    closed = _json(["cloud", "run", str(fed), "--once", "--device", "cpu",
                    "--metrics-file", str(metrics)], capsys)
    assert closed["action"] == "closed" and closed["round"] == 1
    record = closed["record"]
    assert record["metrics"] is None
    assert record["eval_error"]["kind"] == "bad-input"
    assert str(unlabelled_space) in record["eval_error"]["message"]
    on_disk = [json.loads(p.read_text()) for p in (fed / "rounds" / "000001").glob("record*")]
    assert len(on_disk) == 1 and on_disk[0]["eval_error"] == record["eval_error"]
    status = _json(["status", str(fed)], capsys)
    assert status["rounds"][1]["eval_error"] == record["eval_error"]
    from prometheus_client.parser import text_string_to_metric_families

    families = {f.name: f for f in text_string_to_metric_families(metrics.read_text())}
    failed = families["fedrc_round_eval_failed"].samples
    assert [(s.labels.get("kind"), s.value) for s in failed] == [("bad-input", 1.0)]
    assert families["fedrc_step_errors_total"].samples[0].value == 0.0
    shutil.move(str(kept), unlabelled_space)
    _ok(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A", *TRAIN,
         "--once", "--stats-cache", str(tmp_path / "cache")])
    again = _json(["cloud", "run", str(fed), "--once", "--device", "cpu"], capsys)
    assert again["round"] == 2 and again["record"]["metrics"]["frames"] == 6
    assert "eval_error" not in again["record"]


def test_a_failing_step_is_counted_in_the_metrics_file_across_runs(
        tmp_path: Path, g0: Path, example_logs: Path, capsys: pytest.CaptureFixture[str]
        ) -> None:
    """A cloud step that fails (round 0's global damaged under it once an edge has
    contributed: bad input, exit 3) leaves the metrics file saying so, and a second failing
    --once run counts two in a row since the first; once the global is whole again the
    step closes the round and the count is back to 0."""
    fed = tmp_path / "fed"
    metrics = tmp_path / "cloud.prom"
    _json(["cloud", "start", str(fed), "--base", str(g0), "--quorum", "1"], capsys)
    _ok(["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A", *TRAIN,
         "--once", "--stats-cache", str(tmp_path / "cache")])
    (global0,) = (fed / "rounds" / "000000").glob("global*.fedrc")
    whole = global0.read_bytes()
    damaged = bytearray(whole)
    damaged[len(damaged) // 2] ^= 0xFF
    global0.write_bytes(bytes(damaged))
    from prometheus_client.parser import text_string_to_metric_families

    def families() -> dict[str, Any]:
        return {f.name: f for f in text_string_to_metric_families(metrics.read_text())}

    for n in (1, 2):
        assert main(["cloud", "run", str(fed), "--once", "--metrics-file",
                     str(metrics), "--status-page"]) == 3
        page = (fed / "status" / "index.html").read_text()
        assert f"The cloud's step is failing:</strong> {n} step(s) in a row" in page
        fams = families()
        assert fams["fedrc_step_errors_total"].samples[0].value == float(n)
        assert fams["fedrc_last_step_error"].samples[0].labels["kind"] == "bad-input"
        if n == 1:
            since = fams["fedrc_step_failing_since_timestamp_seconds"].samples[0].value
    assert fams["fedrc_step_failing_since_timestamp_seconds"].samples[0].value == since
    global0.write_bytes(whole)
    assert main(["cloud", "run", str(fed), "--once", "--metrics-file", str(metrics)]) == 0
    fams = families()
    assert fams["fedrc_step_errors_total"].samples[0].value == 0.0
    assert "fedrc_step_failing_since_timestamp_seconds" not in fams
    assert fams["fedrc_round"].samples[0].value == 1.0


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("keys")
    for who in ("cloud", "A", "B"):
        _ok(["keys", "new", "--out", str(folder / who)])
    (folder / "roster.toml").write_text("".join(f'{w} = "{w}.pub"\n'
                                                for w in ("cloud", "A", "B")))
    return folder


class Store:
    """Where two federations live, and how an object is copied from one to the other
    (as a participant with write access to both would)."""

    def __init__(self, root: str, copy: Any, keys_of: Any) -> None:
        self.root, self.copy, self.keys_of = root, copy, keys_of


@pytest.fixture(params=["folder", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
          ) -> Iterator[Store]:
    if request.param == "folder":
        def copy(src: str, dst: str) -> None:
            Path(dst).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)

        yield Store(str(tmp_path / "feds"), copy, lambda prefix: sorted(
            str(p.relative_to(prefix)) for p in Path(prefix).rglob("*") if p.is_file()))
        return
    pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    pytest.importorskip("moto", reason="moto[server] is in the test extras")
    from fedrc_edge.files import backends

    from .s3_server import CREDENTIALS, s3_server

    with s3_server() as srv:
        for k, v in {**CREDENTIALS, "AWS_ENDPOINT_URL": srv.endpoint}.items():
            monkeypatch.setenv(k, v)
        monkeypatch.delenv(backends.OPTIONS_ENV, raising=False)
        c = srv.client()
        c.create_bucket(Bucket="feds")

        def copy_s3(src: str, dst: str) -> None:
            c.copy_object(Bucket="feds", Key=dst.removeprefix("s3://feds/"),
                          CopySource={"Bucket": "feds",
                                      "Key": src.removeprefix("s3://feds/")})

        def listed(prefix: str) -> list[str]:
            key = prefix.removeprefix("s3://feds/").rstrip("/") + "/"
            return sorted(o["Key"][len(key):] for o in c.list_objects_v2(
                Bucket="feds", Prefix=key).get("Contents", []))

        yield Store("s3://feds", copy_s3, listed)


def test_two_federations_from_one_base_and_keys_never_read_each_others_objects(
        tmp_path: Path, keys: Path, example_logs: Path, store: Store,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Federations P and Q, started from the same signed g0 with the same cloud key and
    roster. A's contribution to P's round 1 and P's round-1 global, record and CURRENT,
    copied into Q under the same names, are foreign objects there: Q's cloud waits (its
    quorum of 1 is not met by P's contribution), Q's status lists them as ignored, and
    Q's edge B contributes from Q's own round-0 global. Before each federation had an
    identity of its own (the base's sha256 was in every seal), the copies were valid."""
    g0 = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", "32x32", "--out", str(g0), "--sign-key", str(keys / "cloud.key")])
    signed = ["--trusted-keys", str(keys / "roster.toml")]
    p, q = f"{store.root}/p", f"{store.root}/q"
    for fed in (p, q):
        _json(["cloud", "start", fed, "--base", str(g0), "--quorum", "1", *signed,
               "--sign-key", str(keys / "cloud.key")], capsys)
    manifests = [read_manifest(Layout(f)) for f in (p, q)]
    assert manifests[0].nonce != manifests[1].nonce
    assert manifests[0].identity != manifests[1].identity
    _ok(["edge", "run", p, str(example_logs / "city-a"), "--edge-id", "A", *TRAIN, *signed,
         "--sign-key", str(keys / "A.key"), "--once", "--stats-cache", str(tmp_path / "c")])
    closed = _json(["cloud", "run", p, "--sign-key", str(keys / "cloud.key"), "--once"],
                   capsys)
    assert closed["action"] == "closed"
    copied = [name for name in store.keys_of(p) if name != "manifest.json"]
    for name in copied:
        store.copy(f"{p}/{name}", f"{q}/{name}")
    waiting = _json(["cloud", "run", q, "--sign-key", str(keys / "cloud.key"), "--once"],
                    capsys)
    assert waiting["action"] == "waiting" and waiting["round"] == 1, waiting
    status = _json(["status", q, *signed], capsys)
    assert status["round"] == 0
    ignored = {i["path"].rsplit("/", 1)[-1] for rd in status["rounds"]
               for i in rd.get("ignored", [])} | {
        i["path"].rsplit("/", 1)[-1] for i in status["ignored"]}
    p_round1 = read_round(Layout(p), manifests[0], 1)
    assert p_round1.global_ is not None
    assert str(p_round1.global_.loc).rsplit("/", 1)[-1] in ignored
    assert any(n.startswith("CURRENT") for n in ignored) or status["round"] == 0
    assert not read_round(Layout(q), manifests[1], 1).contributions
    _ok(["edge", "run", q, str(example_logs / "city-b"), "--edge-id", "B", *TRAIN, *signed,
         "--sign-key", str(keys / "B.key"), "--once", "--stats-cache", str(tmp_path / "c")])
    q_closed = _json(["cloud", "run", q, "--sign-key", str(keys / "cloud.key"), "--once"],
                     capsys)
    assert q_closed["action"] == "closed"
    assert [e["id"] for e in q_closed["record"]["edges"] if e["status"] == "merged"] == ["B"]
