"""Every ``s3://`` output is stored whole (issue 44, item 1), against moto's S3 server on
localhost. The expectation is independent of the tool: boto3 downloads what the store
holds and its sha256 is compared with the local bytes' (hashlib), and safetensors parses
the checkpoints.

Before the fix, every object over one 16 MiB part lost its last partial part (s3fs's
``commit()`` completes a multipart upload with the parts sent so far): the boundary cases
over one part and every ResNet-18 output here failed."""

from __future__ import annotations

import hashlib
import json
import os
import random
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import safetensors

from fedrc_edge.cli import main
from fedrc_edge.errors import FedrcError
from fedrc_edge.files import backends, storage

from .s3_server import CREDENTIALS, S3Server, s3_server

pytest.importorskip("s3fs", reason="s3fs is in the test extras")
pytest.importorskip("moto", reason="moto[server] is in the test extras")
ROOT = Path(__file__).resolve().parents[1]
BUCKET = "whole"
PART = storage.PART_BYTES
# 0, 1, one part minus one, one part, one part plus one, several parts and a remainder
SIZES = (0, 1, PART - 1, PART, PART + 1, 3 * PART + 12_345)


@pytest.fixture(scope="module")
def server() -> Iterator[S3Server]:
    with s3_server() as srv:
        srv.client().create_bucket(Bucket=BUCKET)
        yield srv


@pytest.fixture
def s3(server: S3Server, monkeypatch: pytest.MonkeyPatch) -> S3Server:
    for k, v in CREDENTIALS.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("AWS_ENDPOINT_URL", server.endpoint)
    monkeypatch.delenv(backends.OPTIONS_ENV, raising=False)
    return server


def _stored(srv: S3Server, key: str) -> bytes:
    data: bytes = srv.client().get_object(Bucket=BUCKET, Key=key)["Body"].read()
    return data


def _no_open_uploads(srv: S3Server) -> None:
    assert not srv.client().list_multipart_uploads(Bucket=BUCKET).get("Uploads")


@pytest.mark.parametrize("size", SIZES)
def test_an_output_of_each_boundary_size_is_stored_whole(s3: S3Server, size: int) -> None:
    data = random.Random(size).randbytes(size)
    key = f"sizes/{size}.bin"
    out = storage.output(f"s3://{BUCKET}/{key}")
    out.write(data)
    out.commit()
    stored = _stored(s3, key)
    assert len(stored) == size
    assert hashlib.sha256(stored).hexdigest() == hashlib.sha256(data).hexdigest()
    _no_open_uploads(s3)


def test_a_create_only_output_is_never_overwritten_and_force_replaces_it(s3: S3Server
                                                                         ) -> None:
    key = "create-only/x.bin"
    first = random.Random(1).randbytes(PART + 7)
    storage.write_bytes(f"s3://{BUCKET}/{key}", first)
    with pytest.raises(FedrcError, match="exists"):
        storage.write_bytes(f"s3://{BUCKET}/{key}", b"other")
    assert _stored(s3, key) == first
    second = random.Random(2).randbytes(2 * PART + 1)
    storage.write_bytes(f"s3://{BUCKET}/{key}", second, force=True)
    assert _stored(s3, key) == second
    _no_open_uploads(s3)


def _commits(method: str, path: str, headers: dict[str, str]) -> bool:
    """The request that makes an object appear: a put of a whole object (not a part) or
    a multipart completion."""
    return (method == "PUT" and "partNumber=" not in path) or (
        method == "POST" and "uploadId=" in path)


@pytest.mark.parametrize("size", (5, PART + 5))
def test_a_lost_response_to_a_create_only_write_is_settled_by_what_the_store_holds(
        server: S3Server, monkeypatch: pytest.MonkeyPatch, size: int) -> None:
    """Through a fault-injecting proxy: the server stores the object, then the connection
    is cut before the client has the answer (``reset-after``); botocore retries, the
    store refuses the retry (the object exists): the write is this one's (its size and MD5
    ETag are the ones sent) and succeeds. A refusal on the first attempt is someone
    else's object, even one holding the same bytes (a second instance racing this one)."""
    from .fault_proxy import Fault, Plan, fault_proxy

    data = random.Random(size).randbytes(size)
    plan = Plan([Fault("reset-after", _commits)])
    for k, v in CREDENTIALS.items():
        monkeypatch.setenv(k, v)
    monkeypatch.delenv(backends.OPTIONS_ENV, raising=False)
    with fault_proxy(server.endpoint, plan) as endpoint:
        monkeypatch.setenv("AWS_ENDPOINT_URL", endpoint)
        url = f"s3://{BUCKET}/lost/{size}.bin"
        storage.write_bytes(url, data)
        assert [k for k, _, _ in plan.injected] == ["reset-after"]
        with pytest.raises(FedrcError, match="exists"):
            storage.write_bytes(url, data)  # refused at once: not this write's object
        assert storage.create_exclusive(url, data) is False
    assert _stored(server, f"lost/{size}.bin") == data
    _no_open_uploads(server)


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    capsys.readouterr()
    assert main([*args, "--json"]) == 0, (args, capsys.readouterr().err)
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    return doc


def _same(srv: S3Server, key: str, doc: dict[str, Any], local: Path) -> bytes:
    """The stored object's sha256 is the one the command reported for what it wrote (a
    checkpoint's header names its own location, so its bytes differ from the local
    run's), or else the local run's file's."""
    stored = _stored(srv, key)
    want = doc.get("sha256") or hashlib.sha256(local.read_bytes()).hexdigest()
    assert hashlib.sha256(stored).hexdigest() == want, key
    if "sha256" not in doc:
        assert len(stored) == local.stat().st_size, key
    return stored


def _parses(tmp: Path, data: bytes) -> None:
    path = tmp / "parsed.fedrc"
    path.write_bytes(data)
    with safetensors.safe_open(str(path), "np") as f:
        for k in f.keys():
            f.get_tensor(k)


def _messages(path: Path) -> list[tuple[str, int, int]]:
    """Every message of an MCAP file by the official reader, through its summary."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [(c.topic, m.log_time, len(m.data))
                for _, c, m in make_reader(fh).iter_messages()]


def test_every_writer_stores_a_resnet18_whole(s3: S3Server, tmp_path: Path,
                                              example_logs: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """init, ingest, merge, predict and export with ResNet-18 (66 MiB, five parts), each
    once to s3:// and once to a local file: the stored bytes are the local file's."""
    s3url = f"s3://{BUCKET}/writers"
    loc = tmp_path / "local"
    loc.mkdir()
    size = ["--input-size", "32x48"]
    logs = str(example_logs / "city-a")
    test = str(example_logs / "test")

    def both(make: Any, name: str) -> bytes:
        doc = make(f"{s3url}/{name}", s3url)
        make(str(loc / name), str(loc))
        return _same(s3, f"writers/{name}", doc, loc / name)

    g0 = both(lambda out, _: _run(["init", "--model", "deeplabv3plus-resnet18",
                                   "--label-space", "camvid11", *size, "--out", out],
                                  capsys), "g0.fedrc")
    assert len(g0) > 3 * PART
    _parses(tmp_path, g0)
    e = both(lambda out, at: _run(["ingest", logs, "--base", f"{at}/g0.fedrc", "--edge-id",
                                   "city-a", "--local-steps", "1", "--device", "cpu",
                                   "--out", out], capsys), "a.fedrc")
    _parses(tmp_path, e)
    g1 = both(lambda out, at: _run(["merge", f"{at}/a.fedrc", "--base", f"{at}/g0.fedrc",
                                    "--out", out], capsys), "g1.fedrc")
    _parses(tmp_path, g1)
    for where in (f"{s3url}/p.mcap", str(loc / "p.mcap")):  # it names its checkpoint
        _run(["predict", f"{where.rsplit('/', 1)[0]}/g1.fedrc", test, "--device", "cpu",
              "--out", where], capsys)
    stored = tmp_path / "stored.mcap"
    stored.write_bytes(_stored(s3, "writers/p.mcap"))
    assert _messages(stored) == _messages(loc / "p.mcap")
    pytest.importorskip("onnx", reason="the onnx extra is in the test extras")
    # from one checkpoint to both places (the model's metadata names its checkpoint)
    model = both(lambda out, _: _run(["export", f"{s3url}/g1.fedrc", "--onnx", out], capsys),
                 "m.onnx")
    assert len(model) > PART
    _no_open_uploads(s3)


def test_a_resnet18_federation_on_s3_stores_every_object_whole(
        s3: S3Server, tmp_path: Path, example_logs: Path) -> None:
    """cloud start, two edges' runs and the cloud's run as OS processes on s3:// with
    ResNet-18: the round-0 global, both contributions and round 1's global are whole
    (boto3's bytes parse with safetensors), and round 1's global is what the edges
    trained from (before the fix the first edge exited 3: offsets outside the file)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-resnet18", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    fed = f"s3://{BUCKET}/fed"

    def run(*args: str) -> dict[str, Any]:
        p = subprocess.run([sys.executable, "-m", "fedrc_edge.cli", *args, "--json"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, (args, p.stderr)
        doc: dict[str, Any] = json.loads(p.stdout)
        return doc

    run("cloud", "start", fed, "--base", str(g0), "--quorum", "2", "--rounds", "1")
    for edge, logs in (("A", "city-a"), ("B", "city-b")):
        assert run("edge", "run", fed, str(example_logs / logs), "--edge-id", edge,
                   "--local-steps", "1", "--device", "cpu", "--once")["action"] == "contributed"
    assert run("cloud", "run", fed, "--once")["action"] == "closed"
    c = s3.client()
    keys = sorted(o["Key"] for o in c.list_objects_v2(Bucket=BUCKET, Prefix="fed/")
                  ["Contents"])
    checkpoints = [k for k in keys if k.endswith(".fedrc")]
    assert len(checkpoints) == 4, keys  # two globals, two contributions
    for k in checkpoints:
        data = _stored(s3, k)
        assert len(data) > 3 * PART, k
        _parses(tmp_path, data)
    first = next(k for k in checkpoints if "/000000/" in k)
    assert hashlib.sha256(_stored(s3, first)).digest() == hashlib.sha256(
        g0.read_bytes()).digest()
    _no_open_uploads(s3)
