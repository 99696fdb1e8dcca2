"""Logs, checkpoints, state and the statistics cache on ``s3://``, against a real S3 server
on localhost (moto's standalone server, spoken to over HTTP): the whole loop gives the same
tensors and metrics as on local files, outputs appear whole or not at all and are never
overwritten without --force, and an unchanged remote log is not read again."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch

from fedrc_edge.cli import main
from fedrc_edge.errors import FedrcError
from fedrc_edge.files import backends, storage
from fedrc_edge.formats.checkpoint import load_all

from .s3_server import CREDENTIALS, S3Server, s3_server

pytest.importorskip("s3fs", reason="s3fs is in the test extras")
pytest.importorskip("moto", reason="moto[server] is in the test extras")
BUCKET = "fleet"


@pytest.fixture(scope="module")
def server() -> Iterator[S3Server]:
    with s3_server() as srv:
        yield srv


@pytest.fixture
def s3(server: S3Server, monkeypatch: pytest.MonkeyPatch, example_logs: Path
       ) -> Iterator[S3Server]:
    """A fresh bucket holding the example logs (uploaded with boto3), credentials and the
    endpoint in the standard AWS variables."""
    for k, v in CREDENTIALS.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("AWS_ENDPOINT_URL", server.endpoint)
    monkeypatch.delenv(backends.OPTIONS_ENV, raising=False)
    c = server.client()
    c.create_bucket(Bucket=BUCKET)
    server.upload_tree(example_logs, BUCKET, "logs")
    yield server
    for page in c.get_paginator("list_objects_v2").paginate(Bucket=BUCKET):
        for o in page.get("Contents", []):
            c.delete_object(Bucket=BUCKET, Key=o["Key"])
    for u in c.list_multipart_uploads(Bucket=BUCKET).get("Uploads", []):
        c.abort_multipart_upload(Bucket=BUCKET, Key=u["Key"], UploadId=u["UploadId"])
    c.delete_bucket(Bucket=BUCKET)


def _loop(logs: str, root: str, cache: str) -> dict[str, Any]:
    """init -> ingest (two edges, SCAFFOLD state in --state-dir) -> merge -> evaluate, all
    through the command line, with every location under ``root``."""
    def at(name: str) -> str:
        return f"{root.rstrip('/')}/{name}"

    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x48", "--strategy", "scaffold", "--out", at("g0.fedrc")]) == 0
    for city in ("city-a", "city-b"):
        assert main(["ingest", f"{logs}/{city}", "--base", at("g0.fedrc"), "--edge-id", city,
                     "--out", at(f"{city}.fedrc"), "--local-steps", "2", "--device", "cpu",
                     "--state-dir", at(f"state/{city}"), "--stats-cache", cache]) == 0
    assert main(["merge", at("city-a.fedrc"), at("city-b.fedrc"), "--base", at("g0.fedrc"),
                 "--out", at("g1.fedrc")]) == 0
    return {}


def _evaluate(capsys: pytest.CaptureFixture[str], checkpoint: str, logs: str
              ) -> dict[str, Any]:
    capsys.readouterr()
    assert main(["evaluate", checkpoint, logs, "--device", "cpu", "--json"]) == 0
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    return doc


def _fetch(server: S3Server, key: str, dest: Path) -> Path:
    server.client().download_file(BUCKET, key, str(dest))
    return dest


def _without_paths(children: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Children as both runs must agree on: not where their files were, nor (for edges) the
    edge file's sha256, which covers its provenance and so its paths."""
    return [{**{k: v for k, v in c.items() if not (k == "sha256" and c["kind"] == "edge")},
             "files": [{k: v for k, v in f.items() if k != "path"}
                       for f in c.get("files", [])]} for c in children]


def test_whole_loop_on_s3_is_bit_identical_to_local(
        s3: S3Server, tmp_path: Path, example_logs: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    local = tmp_path / "local"
    local.mkdir()
    _loop(str(example_logs), str(local), str(tmp_path / "cache"))
    _loop(f"s3://{BUCKET}/logs", f"s3://{BUCKET}/run", f"s3://{BUCKET}/cache")

    keys = {o["Key"] for o in s3.client().list_objects_v2(Bucket=BUCKET)["Contents"]}
    assert {"run/g0.fedrc", "run/city-a.fedrc", "run/city-b.fedrc", "run/g1.fedrc",
            "run/state/city-a/CURRENT", "run/state/city-b/CURRENT"} <= keys
    assert not any(k.endswith("/LOCK") for k in keys)  # released at the end
    assert any(k.startswith("run/state/city-a/rounds/") for k in keys)
    assert any(k.startswith("cache/etags/") for k in keys)
    for name in ("city-a.fedrc", "g1.fedrc"):
        h_local, t_local = load_all(local / name)
        h_local = h_local.to_json()
        h_s3, t_s3 = load_all(_fetch(s3, f"run/{name}", tmp_path / f"s3-{name}"))
        h_s3 = h_s3.to_json()
        assert t_local.keys() == t_s3.keys()
        assert all(torch.equal(t_local[k], t_s3[k]) for k in t_local), name
        assert _without_paths(h_local["children"]) == _without_paths(h_s3["children"])
        # provenance names each input by its URL, with the sha256 of the bytes read
        def logs(h: dict[str, Any]) -> list[tuple[str, int]]:
            return sorted((i["sha256"], i["bytes"]) for i in h["provenance"]["inputs"]
                          if i["role"] == "log")

        assert logs(h_s3) == logs(h_local)
        assert all(i["path"].startswith(f"s3://{BUCKET}/")
                   for i in h_s3["provenance"]["inputs"])
    m_local = _evaluate(capsys, str(local / "g1.fedrc"), str(example_logs / "test"))
    m_s3 = _evaluate(capsys, f"s3://{BUCKET}/run/g1.fedrc", f"s3://{BUCKET}/logs/test")
    assert m_local["confusion"] == m_s3["confusion"]
    assert m_local["paper"] == m_s3["paper"]


def test_s3_output_is_never_overwritten_without_force(
        s3: S3Server, capsys: pytest.CaptureFixture[str]) -> None:
    out = f"s3://{BUCKET}/g0.fedrc"
    args = ["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
            "--input-size", "32x48", "--out", out]
    assert main(args) == 0
    first = s3.client().head_object(Bucket=BUCKET, Key="g0.fedrc")["ETag"]
    capsys.readouterr()
    assert main([*args, "--seed", "1"]) == 3
    assert "exists; pass --force" in capsys.readouterr().err
    assert s3.client().head_object(Bucket=BUCKET, Key="g0.fedrc")["ETag"] == first
    assert main([*args, "--seed", "1", "--force"]) == 0
    assert s3.client().head_object(Bucket=BUCKET, Key="g0.fedrc")["ETag"] != first


def test_object_written_meanwhile_by_another_writer_is_kept(s3: S3Server) -> None:
    """The check before writing passes; another writer puts the object during the upload;
    completing with If-None-Match: * then fails on the server, and the other object stays."""
    out = storage.output(f"s3://{BUCKET}/edge.fedrc")
    out.write(b"ours" * 1000)
    s3.client().put_object(Bucket=BUCKET, Key="edge.fedrc", Body=b"theirs")
    out.seal()
    with pytest.raises(FedrcError, match="written by someone else meanwhile"):
        out.publish()
    body = s3.client().get_object(Bucket=BUCKET, Key="edge.fedrc")["Body"].read()
    assert body == b"theirs"


def test_failed_upload_leaves_no_object_and_no_open_upload(
        s3: S3Server, monkeypatch: pytest.MonkeyPatch) -> None:
    """Three parts are uploaded, then completing the upload fails (as a dropped connection
    would): the multipart upload is aborted, and no object of that name appears."""
    from fedrc_edge.files import s3_upload

    def broken(self: Any, method: str, **kwargs: Any) -> Any:
        raise OSError("connection reset by peer")

    monkeypatch.setattr(s3_upload.S3Upload, "_commit", broken)  # the completion fails
    out = storage.RemoteOutput(f"s3://{BUCKET}/big.fedrc", part_bytes=5 << 20)
    out.write(os.urandom(12 << 20))
    out.seal()
    with pytest.raises(FedrcError, match="cannot write s3://fleet/big.fedrc"):
        out.publish()
    c = s3.client()
    assert "Contents" not in c.list_objects_v2(Bucket=BUCKET, Prefix="big")
    assert c.list_multipart_uploads(Bucket=BUCKET).get("Uploads", []) == []


def test_unchanged_remote_log_is_not_read_again(
        s3: S3Server, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
        ) -> None:
    """The stats cache keys a remote log by ETag and size: a warm run opens no log at all;
    a log replaced by other bytes is read and recomputed."""
    opened: list[str] = []
    real = storage.Source.__init__

    def counting(self: storage.Source, loc: storage.Location, *a: Any, **k: Any) -> None:
        opened.append(str(loc))
        real(self, loc, *a, **k)

    monkeypatch.setattr(storage.Source, "__init__", counting)
    args = ["stats", f"s3://{BUCKET}/logs/city-a", "--cache-dir", f"s3://{BUCKET}/cache",
            "--json"]
    assert main(args) == 0
    cold = json.loads(capsys.readouterr().out)
    assert sum(u.endswith(".mcap") for u in opened) >= 2
    opened.clear()
    assert main(args) == 0
    warm = json.loads(capsys.readouterr().out)
    assert not [u for u in opened if u.endswith(".mcap")]
    assert warm == cold
    # another drive's bytes under the same key: a new ETag, read and recomputed
    c = s3.client()
    key = "logs/city-a/veh-a1/drive-01.mcap"
    other = c.get_object(Bucket=BUCKET, Key="logs/city-b/veh-b1/drive-01.mcap")["Body"].read()
    c.put_object(Bucket=BUCKET, Key=key, Body=other)
    assert main(args) == 0
    changed = json.loads(capsys.readouterr().out)
    assert f"s3://{BUCKET}/{key}" in opened
    files = {f["path"]: f for v in changed["vehicles"] for f in v["files"]}
    assert files[f"s3://{BUCKET}/{key}"]["sha256"] == hashlib.sha256(other).hexdigest()
    assert changed["vehicles"][0]["mean"] != cold["vehicles"][0]["mean"]


def test_storage_option_names_the_endpoint(
        s3: S3Server, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
        ) -> None:
    monkeypatch.delenv("AWS_ENDPOINT_URL")
    assert main(["--storage-option", f"endpoint_url={s3.endpoint}", "inspect",
                 f"s3://{BUCKET}/logs/city-a/veh-a1/drive-01.mcap", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["pairs"] == 10 and doc["vehicle_id"]
    assert main(["--storage-option", "endpoint_url", "inspect", "s3://x/y"]) == 2


def test_remote_reads_are_ranged_and_bounded(s3: S3Server, monkeypatch: pytest.MonkeyPatch
                                            ) -> None:
    """A read far into a 24 MiB object fetches the block there (and the next, ahead), not
    the object; streaming it whole fetches each byte once, in blocks."""
    import s3fs

    fetched: list[tuple[int, int]] = []
    real = s3fs.core.S3File._fetch_range

    def recording(self: Any, start: int, end: int) -> bytes:
        fetched.append((start, end))
        data: bytes = real(self, start, end)
        return data

    monkeypatch.setattr(s3fs.core.S3File, "_fetch_range", recording)
    c = s3.client()
    blob = os.urandom(24 << 20)
    c.put_object(Bucket=BUCKET, Key="blob", Body=blob)
    with storage.Source(f"s3://{BUCKET}/blob", block=1 << 20) as src:
        assert src.pread(100, 20 << 20) == blob[20 << 20: (20 << 20) + 100]
        assert sum(b - a for a, b in fetched) <= 2 << 20
        assert all(b - a <= 1 << 20 for a, b in fetched)
    fetched.clear()
    with storage.Source(f"s3://{BUCKET}/blob", block=4 << 20) as src:
        assert b"".join(src.chunks()) == blob
    assert sorted(fetched) == [(i << 22, (i + 1) << 22) for i in range(6)]
    assert storage.sha256(f"s3://{BUCKET}/blob") == hashlib.sha256(blob).hexdigest()


def test_readme_object_store_commands_run_as_written(
        s3: S3Server, example_logs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The README's object-store block, against the test server: its endpoints become the
    server's, its bucket holds the example logs where the block expects them."""
    import contextlib
    import io
    import re
    import shlex

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = readme[readme.index("## An edge on a Ray cluster and an object store"):]
    block = block[: block.index("\n## ")]
    text = block.replace("\\\n", " ")
    lines = [ln.strip() for ln in text.splitlines() if ln.startswith("    fedrc ")
             and "s3://" in ln]
    assert len(lines) == 5
    endpoint = re.search(r"export AWS_ENDPOINT_URL=(\S+)", block)
    assert endpoint is not None
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3.endpoint)
    for city in ("city-a", "city-b"):
        s3.upload_tree(example_logs / city, BUCKET, f"{city}/logs")
    s3.upload_tree(example_logs / "test", BUCKET, "test-logs")
    for line in lines:
        argv = shlex.split(re.sub(r"http://minio\.\S+", s3.endpoint, line.split("#")[0]))[1:]
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(argv) == 0, line
    keys = {o["Key"] for o in s3.client().list_objects_v2(Bucket=BUCKET)["Contents"]}
    assert {"global/g0.fedrc", "round-1/city-a.fedrc", "round-1/city-b.fedrc",
            "global/g1.fedrc"} <= keys


def test_predictions_written_to_s3_open_in_the_mcap_reader(
        s3: S3Server, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`predict --out s3://...` uploads a whole MCAP (read back with the official reader)."""
    from mcap.reader import make_reader

    g0 = f"s3://{BUCKET}/g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x48", "--out", g0]) == 0
    capsys.readouterr()
    out = f"s3://{BUCKET}/predictions/city-a.mcap"
    assert main(["predict", g0, f"s3://{BUCKET}/logs/test/city-a", "--out", out,
                 "--device", "cpu", "--json"]) == 0
    frames = json.loads(capsys.readouterr().out)["frames"]
    local = _fetch(s3, "predictions/city-a.mcap", tmp_path / "p.mcap")
    with open(local, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    assert frames > 0 and summary.statistics.message_count >= frames


def test_object_replaced_while_read_is_an_error_not_a_mix(s3: S3Server) -> None:
    """Reads of one opened object are pinned to the ETag seen at open (If-Match)."""
    c = s3.client()
    c.put_object(Bucket=BUCKET, Key="log.mcap", Body=b"a" * (3 << 20))
    with storage.Source(f"s3://{BUCKET}/log.mcap", block=1 << 20, prefetch=False) as src:
        assert src.pread(4, 0) == b"aaaa"
        c.put_object(Bucket=BUCKET, Key="log.mcap", Body=b"b" * (3 << 20))
        with pytest.raises(FedrcError, match="changed or failed while reading"):
            src.pread(4, 2 << 20)
