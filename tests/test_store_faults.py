"""Store faults at every request kind the runners make (issue 44, item 5): the federation's
runners as OS processes, talking to moto's S3 server on localhost through a
fault-injecting proxy (tests/fault_proxy.py), with one fault of each kind (503 SlowDown,
a connection reset before the server sees the request, one reset after it acted, half a
body) at each request kind (list, head, ranged get, put, multipart create, part,
complete), for each runner's step in turn (cloud start, each edge, the cloud's close).
The outcome, every round's global tensors and merged edges, equals the
fault-free run's; no multipart upload is left open. A fault that outlasts the client's
retries ends the step with one error line naming the request and the store's answer
(exit 3), and the next step picks up from the files.

The model is ResNet-18 at 32x32 (66 MiB: four 16 MiB parts), so that every upload of a
checkpoint is multipart and every read of one is ranged."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import safetensors.numpy

from .fault_proxy import Fault, Plan, fault_proxy
from .s3_server import CREDENTIALS, S3Server, s3_server

pytest.importorskip("s3fs", reason="s3fs is in the test extras")
pytest.importorskip("moto", reason="moto[server] is in the test extras")
ROOT = Path(__file__).resolve().parents[1]
BUCKET = "faults"
KINDS = ("slowdown", "reset-before", "reset-after", "short-body")


def _is(kind: str):  # type: ignore[no-untyped-def]
    """A request kind, from the method, the query and the headers as S3 clients send them."""
    def match(method: str, path: str, headers: dict[str, str]) -> bool:
        query = path.partition("?")[2]
        if kind == "list":
            return method == "GET" and "list-type=2" in query
        if kind == "head":
            return method == "HEAD"
        if kind == "get":
            return method == "GET" and "list-type" not in query and "range" not in headers \
                and "uploads" not in query
        if kind == "ranged-get":
            return method == "GET" and "range" in headers
        if kind == "put":
            return method == "PUT" and "partNumber=" not in query \
                and "x-amz-copy-source" not in headers
        if kind == "create":
            return method == "POST" and query.startswith("uploads")
        if kind == "part":
            return method == "PUT" and "partNumber=" in query
        if kind == "complete":
            return method == "POST" and "uploadId=" in query
        raise AssertionError(kind)
    return match


# every read the runners make is ranged (a small file in one bounded range request, a
# checkpoint in 16 MiB ranges): a whole-object GET is no request kind of theirs
REQUESTS = ("list", "head", "ranged-get", "put", "create", "part", "complete")


@pytest.fixture(scope="module")
def server() -> Iterator[S3Server]:
    with s3_server() as srv:
        srv.client().create_bucket(Bucket=BUCKET)
        yield srv


@pytest.fixture(scope="module")
def g0(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("g0") / "g0.fedrc"
    subprocess.run([sys.executable, "-m", "fedrc_edge.cli", "init", "--model",
                    "deeplabv3plus-resnet18", "--label-space", "camvid11", "--input-size",
                    "32x32", "--out", str(out)], cwd=ROOT, check=True,
                   env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True)
    return out


class Runner:
    """`fedrc` as an OS process against ``endpoint`` (the proxy or the server)."""

    def __init__(self, endpoint: str, extra: dict[str, str] | None = None) -> None:
        self.env = {**os.environ,
                    **CREDENTIALS, "AWS_ENDPOINT_URL": endpoint, "PYTHONPATH": str(ROOT),
                    **(extra or {})}

    def __call__(self, *args: str) -> tuple[int, dict[str, Any], str]:
        p = subprocess.run([sys.executable, "-m", "fedrc_edge.cli", *args, "--json"],
                           cwd=ROOT, env=self.env, capture_output=True, text=True,
                           timeout=900)
        doc = json.loads(p.stdout) if p.returncode == 0 and p.stdout.strip() else {}
        return p.returncode, doc, p.stderr


def _steps(fed: str, g0: Path, logs: Path) -> list[tuple[str, list[str]]]:
    """The federation's steps, each a runner and its arguments."""
    return [("cloud start", ["cloud", "start", fed, "--base", str(g0), "--quorum", "2",
                             "--rounds", "1"]),
            ("edge A", ["edge", "run", fed, str(logs / "city-a"), "--edge-id", "A",
                        "--local-steps", "1", "--once"]),
            ("edge B", ["edge", "run", fed, str(logs / "city-b"), "--edge-id", "B",
                        "--local-steps", "1", "--once"]),
            ("cloud run", ["cloud", "run", fed, "--once"])]


def _federation(run: Runner, fed: str, g0: Path, logs: Path) -> None:
    for _, args in _steps(fed, g0, logs):
        code, _, err = run(*args)
        assert code == 0, (args, err)


def _outcome(srv: S3Server, prefix: str, tmp: Path) -> dict[str, Any]:
    """Round 1's global tensors and merged edges, read with boto3 and safetensors."""
    c = srv.client()
    keys = [o["Key"] for o in c.list_objects_v2(Bucket=BUCKET, Prefix=prefix)["Contents"]]
    (glob,) = [k for k in keys if "/rounds/000001/global" in k]
    local = tmp / "global.fedrc"
    c.download_file(BUCKET, glob, str(local))
    (record,) = [k for k in keys if "/rounds/000001/record" in k]
    rec = json.loads(c.get_object(Bucket=BUCKET, Key=record)["Body"].read())
    tensors = safetensors.numpy.load_file(str(local))
    return {"tensors": {k: v for k, v in tensors.items() if not k.startswith("__")},
            "merged": sorted(e["id"] for e in rec["edges"] if e["status"] == "merged")}


def test_every_fault_kind_at_every_request_kind_changes_nothing(
        server: S3Server, g0: Path, example_logs: Path, tmp_path: Path) -> None:
    _federation(Runner(server.endpoint), "s3://faults/clean", g0, example_logs)
    clean = _outcome(server, "clean/", tmp_path)
    planned = [(k, r) for r in REQUESTS for k in KINDS
               if not (k == "short-body" and r not in ("ranged-get", "list"))]
    matrix: dict[str, set[tuple[str, str]]] = {}
    met: set[tuple[str, str]] = set()
    for step, args in _steps("s3://faults/faulty", g0, example_logs):
        # every runner meets the whole plan: one fault of each kind at each request kind
        plan = Plan([Fault(k, _is(r)) for k, r in planned])
        with fault_proxy(server.endpoint, plan) as endpoint:
            code, _, err = Runner(endpoint)(*args)
        assert code == 0, (step, err)
        matrix[step] = {(k, r) for (k, r), f in zip(planned, plan.faults, strict=True)
                        if f.times == 0}
        met |= matrix[step]
        print(f"{step}: {len(plan.injected)} faults in {plan.requests} requests: "
              f"{sorted(matrix[step])}")
    missing = sorted(set(planned) - met)
    assert not missing, f"planned faults never met their request: {missing}"
    for step in ("edge A", "edge B", "cloud run"):  # each upload and reads a checkpoint
        assert {r for _, r in matrix[step]} >= {"list", "ranged-get", "create", "part",
                                                 "complete"}, (step, matrix[step])
    faulty = _outcome(server, "faulty/", tmp_path)
    assert faulty["merged"] == clean["merged"] == ["A", "B"]
    assert faulty["tensors"].keys() == clean["tensors"].keys()
    for k, v in clean["tensors"].items():
        assert (faulty["tensors"][k] == v).all(), k
    assert not server.client().list_multipart_uploads(Bucket=BUCKET).get("Uploads")


def test_a_fault_past_the_retries_is_one_error_line_and_the_next_step_picks_up(
        server: S3Server, g0: Path, example_logs: Path) -> None:
    """Every put answered SlowDown while an edge publishes (two attempts, as
    AWS_MAX_ATTEMPTS=2 sets it): exit 3, one error line naming the request and the
    store's answer, nothing published, no open upload; the next step, with the store
    back, contributes."""
    fed = "s3://faults/outage"
    direct = Runner(server.endpoint)
    assert direct("cloud", "start", fed, "--base", str(g0), "--quorum", "1")[0] == 0
    edge = ["edge", "run", fed, str(example_logs / "city-a"), "--edge-id", "A",
            "--local-steps", "1", "--once"]
    plan = Plan([Fault("slowdown", _is(r), times=10_000) for r in ("put", "create")])
    with fault_proxy(server.endpoint, plan) as endpoint:
        code, _, err = Runner(endpoint, {"AWS_MAX_ATTEMPTS": "2"})(*edge)
    assert code == 3, err
    errors = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, err
    assert "SlowDown" in errors[0] or "reduce your request rate" in errors[0], errors[0]
    assert any(w in errors[0] for w in ("CreateMultipartUpload", "PutObject",
                                        "create_multipart_upload", "put_object")), errors[0]
    c = server.client()
    keys = [o["Key"] for o in c.list_objects_v2(Bucket=BUCKET, Prefix="outage/")["Contents"]]
    assert not [k for k in keys if "/edges/" in k]
    assert not c.list_multipart_uploads(Bucket=BUCKET).get("Uploads")
    code, doc, err = direct(*edge)
    assert code == 0 and doc["action"] == "contributed", err


def test_an_abort_that_meets_a_fault_is_retried_and_leaves_no_open_upload(
        server: S3Server) -> None:
    """Every part answered SlowDown (past AWS_MAX_ATTEMPTS=2): the upload is aborted,
    and the abort itself meets a reset connection first and is retried; no upload is
    left open (ListMultipartUploads), no object appears."""
    def abort(method: str, path: str, headers: dict[str, str]) -> bool:
        return method == "DELETE" and "uploadId=" in path

    plan = Plan([Fault("slowdown", _is("part"), times=10_000), Fault("reset-before", abort)])
    with fault_proxy(server.endpoint, plan) as endpoint:
        code, _, err = Runner(endpoint, {"AWS_MAX_ATTEMPTS": "2"})(
            "init", "--model", "deeplabv3plus-resnet18", "--label-space", "camvid11",
            "--input-size", "32x32", "--out", "s3://faults/aborted/g.fedrc")
    assert code == 3, err
    assert ("reset-before", "DELETE") in {(k, m) for k, m, _ in plan.injected}
    c = server.client()
    assert not c.list_multipart_uploads(Bucket=BUCKET).get("Uploads")
    assert "Contents" not in c.list_objects_v2(Bucket=BUCKET, Prefix="aborted/")


def test_a_killed_upload_resumes_from_the_parts_the_store_holds(
        server: S3Server, g0: Path, example_logs: Path, tmp_path: Path) -> None:
    """Issue 44, item 6: an edge (with a local --state-dir) is killed (SIGKILL) while its
    contribution's third part is on the wire, two of its N parts acknowledged. The next
    step trains nothing and sends at most N - 2 parts; the object's sha256 is the one the
    state folder recorded for the checkpoint that first step staged; no upload is left
    open and nothing is left in the uploads folder."""
    import hashlib
    import signal
    import time

    fed = "s3://faults/resume"
    direct = Runner(server.endpoint)
    assert direct("cloud", "start", fed, "--base", str(g0), "--quorum", "1")[0] == 0
    state = tmp_path / "state"
    edge = [sys.executable, "-m", "fedrc_edge.cli", "edge", "run", fed,
            str(example_logs / "city-a"), "--edge-id", "A", "--local-steps", "1",
            "--state-dir", str(state), "--once", "--json"]

    def contribution_part(n: int | None):  # type: ignore[no-untyped-def]
        def match(method: str, path: str, headers: dict[str, str]) -> bool:
            return method == "PUT" and "/edges/" in path and (
                f"partNumber={n}" in path if n else "partNumber=" in path)
        return match

    plan = Plan([Fault("hang", contribution_part(3))])
    with fault_proxy(server.endpoint, plan) as endpoint:
        first = subprocess.Popen(edge, cwd=ROOT, env=Runner(endpoint).env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 600
        while not plan.injected and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert plan.injected, first.communicate()[1][-2000:]
        first.send_signal(signal.SIGKILL)
        first.wait()
        plan.release.set()
    c = server.client()
    assert len(c.list_multipart_uploads(Bucket=BUCKET).get("Uploads", [])) == 1
    size = next(state.glob("uploads/*.spill")).stat().st_size
    parts = -(-size // (16 << 20))
    assert parts >= 4
    counting = Plan([Fault("slowdown", contribution_part(None), times=0)])
    seen: list[str] = []

    def count(method: str, path: str, headers: dict[str, str]) -> bool:
        if contribution_part(None)(method, path, headers):
            seen.append(path)
        return False

    counting.faults.append(Fault("slowdown", count, times=1))
    with fault_proxy(server.endpoint, counting) as endpoint:
        code, doc, err = Runner(endpoint)(*edge[3:-1])
    assert code == 0 and doc["action"] == "contributed", err
    assert "resumed" in doc["message"]
    assert len(seen) <= parts - 2, seen
    pointer = json.loads((state / "CURRENT").read_text())
    key = doc["path"].removeprefix("s3://faults/")
    stored = c.get_object(Bucket=BUCKET, Key=key)["Body"].read()
    assert hashlib.sha256(stored).hexdigest() == pointer["checkpoint_sha256"] == doc["sha256"]
    assert not c.list_multipart_uploads(Bucket=BUCKET).get("Uploads")
    assert not list((state / "uploads").iterdir())
