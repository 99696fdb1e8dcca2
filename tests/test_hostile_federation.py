"""A federation that survives a hostile participant (formats/federation.md §8): edge C holds
credentials that can write anywhere in the federation's folder or bucket and writes by hand
what issue 28 tried. The cloud and the honest edges A and B run as separate OS processes
(`fedrc cloud run`, `fedrc edge run`, `fedrc status`), on a local folder and on moto's S3
server. Each attack asserts what must follow: the honest edges merged, the global the
cloud's, the planted object named by `status` as a foreign object, the flood bounded."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

from fedrc_edge.formats.checkpoint import read_header
from fedrc_edge.formats.federation import Layout, read_manifest, read_round

from .s3_server import CREDENTIALS, S3Server, requests_in, s3_server
from .test_federation import (  # noqa: F401 (store: a fixture; keys: conftest's)
    EDGES,
    ROOT,
    SIZE,
    TRAIN,
    Fed,
    _logs,
    _ok,
    store,
)

SEAL = "ab" * 64  # a name of a sealed shape whose seal does not verify
FLOOD = 5000


class Attacker:
    """Edge C's hand on the store: it writes objects where it likes."""

    def __init__(self, put: Callable[[str, bytes], None], get: Callable[[str], bytes],
                 sparse: Callable[[str, int], None]) -> None:
        self.put, self.get, self.sparse = put, get, sparse


def _c_contribution(fed: Fed, base: str) -> bytes:
    """C's own signed contribution to the round ``base`` opens, trained by hand."""
    out = fed.work / f"c-{time.monotonic_ns()}.fedrc"
    _ok(["ingest", str(_logs(fed.logs, "C")), "--base", _local(fed, base), "--edge-id", "C",
         *TRAIN, "--sign-key", str(fed.keys / "C.key"), "--out", str(out),
         "--stats-cache", str(fed.work / "cache")])
    return out.read_bytes()


def _local(fed: Fed, loc: str) -> str:
    """A local copy of an object (ingest by hand reads local files here)."""
    if "://" not in loc:
        return loc
    import fsspec

    dst = fed.work / f"copy-{time.monotonic_ns()}.fedrc"
    with fsspec.open(loc, "rb", endpoint_url=os.environ["AWS_ENDPOINT_URL"]) as src:
        dst.write_bytes(src.read())
    return str(dst)


def _global(fed: Fed, r: int) -> str:
    layout = Layout(fed.root)
    found = read_round(layout, read_manifest(layout), r).global_
    assert found is not None
    return str(found.loc)


def _ignored(status: dict[str, Any], r: int) -> dict[str, str]:
    rd = next(x for x in status["rounds"] if x["round"] == r)
    return {i["path"].rsplit("/rounds/", 1)[1]: i["kind"] for i in rd["ignored"]}


def _scenario(fed: Fed, c: Attacker, requests: Callable[[], int] | None) -> dict[str, Any]:
    fed.start()
    cloud_fp = json.loads(c.get("manifest.json"))["roster"]["cloud"]
    # round 1: C plants a global (a merge of its own contribution, signed by C), a refusal
    # of A, its own contribution in A's folder, a record, and a flood, before A and B
    own = _c_contribution(fed, _global(fed, 0))
    (fed.work / "c.fedrc").write_bytes(own)
    _ok(["merge", str(fed.work / "c.fedrc"), "--sign-key", str(fed.keys / "C.key"),
         "--out", str(fed.work / "c-global.fedrc")])
    c.put("rounds/000001/global.fedrc", (fed.work / "c-global.fedrc").read_bytes())
    c.put(f"rounds/000001/global.{SEAL}.fedrc", (fed.work / "c-global.fedrc").read_bytes())
    c.put(f"rounds/000001/refused.0000000000000000.{SEAL}.json", json.dumps(
        {"round": 1, "refused": [{"id": "A", "sha256": "0" * 64, "status": "refused",
                                  "weight": None, "reason": "planted", "kind": "screened"}]}
    ).encode())
    c.put(f"rounds/000001/edges/A/{SEAL}.fedrc", own)
    c.put("rounds/000001/edges/A/contribution.fedrc", own)
    c.put(f"rounds/000001/record.{SEAL}.json", json.dumps(
        {"round": 1, "global_sha256": "f" * 64, "closed_at": 0, "closed_by": "quorum",
         "edges": [], "metrics": None, "warnings": []}).encode())
    with ThreadPoolExecutor(16) as pool:
        list(pool.map(lambda i: c.put(f"rounds/000001/edges/junk-{i:05d}.fedrc", b"x"),
                      range(FLOOD)))
    c.sparse(f"rounds/000001/edges/A/{'cd' * 64}.fedrc", 2 << 30)
    assert fed.edge("A")["action"] == "contributed"  # C's copy in A's folder is not A's
    assert fed.edge("A")["action"] == "nothing-to-do"  # its own sealed contribution is
    assert fed.edge("B")["action"] == "contributed"
    before = 0 if requests is None else requests()
    t0 = time.monotonic()
    closed = fed.cloud()
    step_s = time.monotonic() - t0
    step_requests = None if requests is None else requests() - before
    assert closed["action"] == "closed" and closed["round"] == 1, closed
    rec = closed["record"]
    assert [(e["id"], e["status"]) for e in rec["edges"]] == [("A", "merged"), ("B", "merged")]
    assert rec["ignored_count"] >= FLOOD + 7
    head = read_header(_local(fed, _global(fed, 1)))
    assert head.signer is not None and head.signer.fingerprint == cloud_fp
    assert sorted(ch.id for ch in head.children) == ["A", "B"]
    status = fed.run(["status", fed.root, "--json"])
    planted = _ignored(status, 1)
    for rel, kind in {"000001/global.fedrc": "bad-seal", f"000001/global.{SEAL}.fedrc":
                      "bad-seal", f"000001/refused.0000000000000000.{SEAL}.json": "bad-seal",
                      f"000001/edges/A/{SEAL}.fedrc": "bad-seal",
                      "000001/edges/A/contribution.fedrc": "bad-seal",
                      f"000001/record.{SEAL}.json": "bad-seal",
                      "000001/edges/junk-00000.fedrc": "unknown-name"}.items():
        assert planted.get(rel) == kind, (rel, planted.get(rel))
    r1 = next(x for x in status["rounds"] if x["round"] == 1)
    assert r1["ignored_count"] >= FLOOD + 7
    assert {e["id"]: e["status"] for e in r1["edges"]} == {"A": "merged", "B": "merged"}
    genuine_current = c.get("CURRENT")
    # round 2: C replaces CURRENT by a round it made up; nothing ends, skips or rewinds
    c.put("CURRENT", json.dumps({"round": 7, "global": "global.fedrc", "global_sha256":
                                 "f" * 64, "closed_at": 0.0}).encode())
    status = fed.run(["status", fed.root, "--json"])
    assert status["round"] == 1 and not status["ended"]
    assert [i["kind"] for i in status["ignored"]] == ["bad-signature"]
    assert fed.edge("A")["action"] == "contributed"
    assert fed.edge("B")["action"] == "contributed"
    # ... and an unsigned manifest in place of the cloud's is refused by all, with why
    manifest = c.get("manifest.json")
    doc = json.loads(manifest)
    c.put("manifest.json", json.dumps({**doc, "signer": None, "signature": None,
                                       "rules": {**doc["rules"], "quorum": 1}}).encode())
    refused = fed.popen(fed.edge_args("A"))
    _, err = refused.communicate(timeout=300)
    assert refused.returncode == 3 and "is not signed" in err, err
    cloud = fed.popen(["cloud", "run", fed.root, "--sign-key", str(fed.keys / "cloud.key"),
                       "--once"])
    _, err = cloud.communicate(timeout=300)
    assert cloud.returncode == 2 and "manifest is unsigned" in err, err
    c.put("manifest.json", json.dumps({**doc, "rules": {**doc["rules"], "quorum": 1}}
                                      ).encode())  # the cloud's signer, a changed rule
    cloud = fed.popen(["cloud", "run", fed.root, "--sign-key", str(fed.keys / "cloud.key"),
                       "--once"])
    _, err = cloud.communicate(timeout=300)
    assert cloud.returncode == 3 and "signature check failed" in err, err
    c.put("manifest.json", json.dumps({**doc, "signer": None, "signature": None,
                                       "rules": {**doc["rules"], "quorum": 1}}).encode())
    why = fed.popen(["status", fed.root, "--trusted-keys", str(fed.keys / "roster.toml")])
    _, err = why.communicate(timeout=300)
    assert why.returncode == 3 and "is not signed" in err, err
    c.put("manifest.json", manifest)
    assert fed.cloud()["round"] == 2
    # round 3: C re-plants the old genuine CURRENT (a rollback) and round 1's genuine
    # global in round 3's folder (mix and match); both are seen through
    c.put("CURRENT", genuine_current)
    g1_name = _global(fed, 1).rsplit("/", 1)[1]
    c.put(f"rounds/000003/{g1_name}", c.get(f"rounds/000001/{g1_name}"))
    for e in ("A", "B"):
        done = fed.edge(e)
        assert done["action"] == "contributed" and done["round"] == 3, done
    closed = fed.cloud()
    assert closed["action"] == "closed" and closed["round"] == 3
    assert fed.edge("A")["action"] == "federation-ended"
    status = fed.run(["status", fed.root, "--json"])
    assert status["ended"] and _ignored(status, 3)[f"000003/{g1_name}"] == "bad-seal"
    return {"flood_step_s": step_s, "flood_step_requests": step_requests}


def test_a_hostile_edge_on_a_local_folder(tmp_path: Path, keys: Path,  # noqa: F811
                                         example_logs: Path) -> None:
    root = tmp_path / "fed"
    fed = Fed(str(root), {**os.environ, "PYTHONPATH": str(ROOT)}, tmp_path, keys,
              example_logs)

    def put(rel: str, data: bytes) -> None:
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)

    def sparse(rel: str, size: int) -> None:
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "wb") as fh:
            fh.truncate(size)

    out = _scenario(fed, Attacker(put, lambda rel: (root / rel).read_bytes(), sparse), None)
    print(f"flood step: {out['flood_step_s']:.1f} s")


def test_a_hostile_edge_on_s3(tmp_path: Path, keys: Path, example_logs: Path,  # noqa: F811
                              store: tuple[S3Server, Path],  # noqa: F811
                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The same on a bucket; the flood's step is counted in the server's own request log
    (its 'large' object is 64 MiB: moto holds objects in memory)."""
    server, log = store
    for k, v in {**CREDENTIALS, "AWS_ENDPOINT_URL": server.endpoint}.items():
        monkeypatch.setenv(k, v)
    fed = Fed("s3://fed/run", {**os.environ, "PYTHONPATH": str(ROOT)}, tmp_path, keys,
              example_logs)
    c = server.client()

    def put(rel: str, data: bytes) -> None:
        c.put_object(Bucket="fed", Key=f"run/{rel}", Body=data)

    def get(rel: str) -> bytes:
        return bytes(c.get_object(Bucket="fed", Key=f"run/{rel}")["Body"].read())

    def large(rel: str, size: int) -> None:
        put(rel, bytes(min(size, 64 << 20)))

    out = _scenario(fed, Attacker(put, get, large), lambda: len(requests_in(log)))
    print(f"flood step: {out['flood_step_s']:.1f} s, {out['flood_step_requests']} requests")
    assert out["flood_step_requests"] <= 60, out


def _policy(fed: str, keys: Path) -> dict[str, Any]:  # noqa: F811
    import io
    from contextlib import redirect_stdout

    from fedrc_edge.cli import main

    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["cloud", "policy", fed, "--trusted-keys", str(keys / "roster.toml"),
                     "--principal", "A=arn:aws:iam::123456789012:user/edge-a",
                     "--json"]) == 0
    doc: dict[str, Any] = json.loads(buf.getvalue())
    return doc


def test_the_bucket_policy_gives_each_principal_one_statement(keys: Path) -> None:  # noqa: F811
    doc = _policy("s3://fleet/fed", keys)
    statements = doc["bucket_policy"]["Statement"]
    assert len(statements) == 4  # cloud, A, B, C: one each
    by = {s["Principal"]["AWS"]: s for s in statements}
    assert by["arn:aws:iam::ACCOUNT-ID:user/fedrc-cloud"]["Effect"] == "Allow"
    assert by["arn:aws:iam::ACCOUNT-ID:user/fedrc-cloud"]["Resource"] == "arn:aws:s3:::fleet/fed/*"
    a = by["arn:aws:iam::123456789012:user/edge-a"]
    assert a["Effect"] == "Deny" and a["NotResource"] == "arn:aws:s3:::fleet/fed/rounds/*/edges/A/*"
    assert all(s["Sid"].isalnum() for s in statements)  # what AWS admits in a Sid
    assert set(doc["iam"]) == {"cloud", "A", "B", "C"}
    folder = _policy("/srv/fed", keys)
    assert folder["bucket_policy"] is None
    assert [(r["path"], r["owner"]) for r in folder["folders"]][2:] == [
        (f"/srv/fed/rounds/RRRRRR/edges/{e}/", e) for e in EDGES]


def test_moto_enforces_the_printed_iam_policies(tmp_path: Path, keys: Path) -> None:  # noqa: F811
    """moto's IAM authorization mode (reset-auth to 0 actions without auth) enforces the
    identity policies `fedrc cloud policy` prints: edge C's credentials cannot write edge
    A's name, a global or the manifest; they can write C's own folder and read anything.
    (moto evaluates identity policies, not bucket policies: the bucket policy's structure
    is tested above.)"""
    pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    import urllib.request

    import boto3
    import botocore.exceptions

    doc = _policy("s3://fed/run", keys)
    with s3_server(tmp_path / "requests.log") as srv:
        admin = {"endpoint_url": srv.endpoint, "region_name": "us-east-1",
                 "aws_access_key_id": CREDENTIALS["AWS_ACCESS_KEY_ID"],
                 "aws_secret_access_key": CREDENTIALS["AWS_SECRET_ACCESS_KEY"]}
        iam = boto3.client("iam", **admin)
        srv.client().create_bucket(Bucket="fed")
        creds = {}
        for who in ("cloud", "A", "C"):
            iam.create_user(UserName=who)
            iam.put_user_policy(UserName=who, PolicyName="fedrc",
                                PolicyDocument=json.dumps(doc["iam"][who]))
            k = iam.create_access_key(UserName=who)["AccessKey"]
            creds[who] = boto3.client("s3", endpoint_url=srv.endpoint, region_name="us-east-1",
                                      aws_access_key_id=k["AccessKeyId"],
                                      aws_secret_access_key=k["SecretAccessKey"])
        urllib.request.urlopen(urllib.request.Request(  # noqa: S310 (loopback)
            f"{srv.endpoint}/moto-api/reset-auth", data=b"0", method="POST",
            headers={"Content-Type": "text/plain"})).read()
        c, cloud = creds["C"], creds["cloud"]
        c.put_object(Bucket="fed", Key="run/rounds/000001/edges/C/x.fedrc", Body=b"mine")
        cloud.put_object(Bucket="fed", Key="run/rounds/000001/global.x.fedrc", Body=b"g")
        for key in ("run/rounds/000001/edges/A/x.fedrc", "run/rounds/000001/global.y.fedrc",
                    "run/manifest.json", "run/CURRENT"):
            with pytest.raises(botocore.exceptions.ClientError, match="AccessDenied"):
                c.put_object(Bucket="fed", Key=key, Body=b"planted")
        assert c.get_object(Bucket="fed", Key="run/rounds/000001/global.x.fedrc")["Body"
                                                                                    ].read() == b"g"
        listed = c.list_objects_v2(Bucket="fed", Prefix="run/")["Contents"]
        assert sorted(o["Key"] for o in listed) == ["run/rounds/000001/edges/C/x.fedrc",
                                                    "run/rounds/000001/global.x.fedrc"]


def test_a_record_whose_metrics_have_another_shape_is_malformed() -> None:
    """In an unsigned federation anyone may write a round's record: `metrics` that are not
    the cloud's shape (frames, paper and dataset scores, groups, worst) make the record
    malformed, to be ignored, instead of crashing status, the page or the metrics file."""
    from fedrc_edge.formats.federation import RoundRecord

    scores = {"frames": 3, "paper": {"mIoU": 40.0, "mF1": None},
              "dataset": {"mIoU": 41.5}}
    good = {**scores, "groups": {"city-a": scores},
            "worst": {"paper": {"mIoU": {"group": "city-a", "value": 40.0}}}}
    base = {"round": 1, "global_sha256": "f" * 64, "closed_at": 0, "closed_by": "quorum",
            "edges": []}
    assert RoundRecord.from_json({**base, "metrics": good}).metrics == good
    assert RoundRecord.from_json({**base, "metrics": None}).metrics is None
    for bad in ("x", {"paper": "x"}, {**scores, "paper": {"mF1": 1.0}},
                {**scores, "dataset": {"mIoU": "high"}}, {**scores, "groups": {"a": 1}},
                {**scores, "worst": {"paper": {"mIoU": {"group": 1, "value": 2.0}}}}):
        with pytest.raises(ValueError, match="metrics"):
            RoundRecord.from_json({**base, "metrics": bad})
