"""A self-running federation with an update codec (issue 46), on a folder and on moto's S3
server: contributions go up compressed, each round's global is published whole with its
delta and the cloud's carry under the cloud's sealed names, an edge that holds the round
before's global rebuilds the new one from the delta (the store's global to the byte) and an
edge that missed a round downloads it whole; the cloud refuses a contribution of another
codec. The expected global is the same rounds run by hand with the library's merge and the
cloud's downlink on the same contributions."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from fedrc_edge.cli import main
from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.cloud.runner import CloudOptions, _precheck, cloud_step, start_federation
from fedrc_edge.codecs import parse_codec
from fedrc_edge.edge.edge_round import IngestOptions, ingest
from fedrc_edge.edge.runner import edge_step
from fedrc_edge.edge.training import TrainConfig
from fedrc_edge.files import storage
from fedrc_edge.formats.checkpoint import open_checkpoint, read_header
from fedrc_edge.formats.federation import (
    Contribution,
    Current,
    Layout,
    Rules,
    read_manifest,
    read_round,
)
from fedrc_edge.formats.global_delta import read_record
from fedrc_edge.formats.header import CodecRecord
from fedrc_edge.formats.signing import load_roster, load_signing_key

from .s3_server import CREDENTIALS, S3Server, s3_server

EDGES = {"A": ("city-a", "veh-a1"), "B": ("city-b", None), "C": ("city-a", "veh-a2")}


def _ok(args: list[str]) -> None:
    assert main(args) == 0, args


def _logs(example_logs: Path, edge: str) -> Path:
    city, vehicle = EDGES[edge]
    return example_logs / city / vehicle if vehicle else example_logs / city


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _run(fed: str, tmp_path: Path, keys: Path, example_logs: Path, codec: str
         ) -> list[str]:
    """Round 1: A and B; round 2: A and C (C missed round 1); the cloud closes each. Returns
    the log lines of the edges' steps."""
    g0 = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", "32x32", "--out", str(g0), "--sign-key", str(keys / "cloud.key")])
    roster = load_roster(keys / "roster.toml")
    ck = load_signing_key(keys / "cloud.key")
    start_federation(fed, g0, Rules(2, rounds=2, codec=parse_codec(codec).record()), roster,
                     ck)
    lines: list[str] = []
    for edges in (("A", "B"), ("A", "C")):
        for e in edges:
            opts = IngestOptions(e, TrainConfig((32, 32), local_steps=1), seed=1,
                                 state_dir=tmp_path / f"state-{e}",
                                 sign_key=load_signing_key(keys / f"{e}.key"), roster=roster)
            act = edge_step(fed, [_logs(example_logs, e)], opts, say=lines.append)
            assert act.action == "contributed", act
        act = cloud_step(fed, CloudOptions(ck), say=print)
        assert act.action == "closed", act
    return lines


def _check(fed: str, tmp_path: Path, lines: list[str], codec: str, read: object) -> None:
    layout = Layout(storage.location(fed))
    manifest = read_manifest(layout)
    assert manifest.rules.codec_record is not None
    objs = [read_round(layout, manifest, r) for r in (0, 1, 2)]
    for o in objs[1:]:
        assert o.global_ is not None and o.delta is not None and o.carry is not None
        assert not o.ignored  # the delta and the carry are the cloud's sealed objects
        assert o.delta.size < o.global_.size / 3.5  # int8: about a quarter
        for c in o.contributions:
            assert c.size < o.global_.size / 3.5
            with open_checkpoint(c.loc) as e:
                assert e.header.codec is not None and e.header.codec.text() == \
                    parse_codec(codec).record()["name"] + ":block=256"
        rec = read_record(o.delta.loc)
        assert rec.global_sha256 == storage.sha256(o.global_.loc)
    # status, the metrics file and the page report each round's bytes from the listing
    from fedrc_edge.cloud.runner import CloudAction
    from fedrc_edge.federation.metrics_file import cloud_gauges
    from fedrc_edge.federation.status import federation_status, status_lines

    doc = federation_status(fed)
    for o in objs[1:]:
        moved = doc["rounds"][o.round]["bytes"]
        assert o.delta is not None and o.global_ is not None
        assert moved == {"up": sum(c.size for c in o.contributions), "global": o.global_.size,
                         "delta": o.delta.size, "down_per_edge": o.delta.size}
    assert any("MiB up" in x and "MiB down an edge" in x for x in status_lines(doc))
    gauges = {g.name: g for g in cloud_gauges(fed, manifest, CloudAction("closed", 2, ""),
                                              0.0, 1.0)}
    delta2 = objs[2].delta
    assert delta2 is not None
    assert gauges["fedrc_round_bytes_down"].samples[0][1] == delta2.size
    assert gauges["fedrc_round_bytes_up"].samples[0][1] == sum(
        c.size for c in objs[2].contributions)
    # A rebuilt round 1's global from round 0's and the delta; C, which missed round 1,
    # downloaded it whole; both trained from the store's global to the byte
    assert any("round 1's global: rebuilt from round 0's" in x for x in lines), lines
    assert any("round 1's global: downloaded whole" in x for x in lines), lines
    g1 = objs[1].global_
    assert g1 is not None
    for e in ("A", "C"):
        copy = next((tmp_path / f"state-{e}" / "globals").glob("*-r000001.fedrc"))
        assert _sha(copy.read_bytes()) == storage.sha256(g1.loc)
    # the same rounds by hand: merge the same contributions, publish with the same carry
    from fedrc_edge.cloud.downlink import publish_global

    hand = tmp_path / "hand"
    hand.mkdir()
    prev = objs[0].global_
    assert prev is not None
    local_prev = hand / "g0.fedrc"
    storage.copy_file(prev.loc, local_prev)
    carry = None
    for r in (1, 2):
        o = objs[r]
        edges = []
        for c in o.contributions:
            p = hand / f"r{r}-{c.id}.fedrc"
            storage.copy_file(c.loc, p)
            edges.append(p)
        exact = merge(edges, hand / f"exact{r}.fedrc", MergeOptions(base_path=local_prev))
        out = hand / f"g{r}.fedrc"
        publish_global(exact.path, local_prev, _sha(local_prev.read_bytes()), out,
                       hand / f"d{r}.fedrc", parse_codec(codec), carry,
                       hand / f"carry{r}.safetensors", load_signing_key(read) if
                       isinstance(read, Path) else None)
        carry = hand / f"carry{r}.safetensors"
        assert o.global_ is not None  # the same values (headers differ: paths, times)
        store_copy = hand / f"store-g{r}.fedrc"
        storage.copy_file(o.global_.loc, store_copy)
        mine, theirs = load_file(str(out)), load_file(str(store_copy))
        assert mine.keys() == theirs.keys()
        for k in mine:
            assert torch.equal(mine[k], theirs[k]) or k == "__fedrc__.signature", (r, k)
        local_prev = store_copy  # what the edges of the next round started from


def test_a_compressed_federation_on_a_folder(tmp_path: Path, keys: Path,
                                             example_logs: Path) -> None:
    fed = str(tmp_path / "fed")
    lines = _run(fed, tmp_path, keys, example_logs, "int8")
    _check(fed, tmp_path, lines, "int8", keys / "cloud.key")


@pytest.fixture(scope="module")
def store() -> Iterator[S3Server]:
    pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    with s3_server() as srv:
        srv.client().create_bucket(Bucket="fed")
        yield srv


def test_a_compressed_federation_on_s3(tmp_path: Path, keys: Path, example_logs: Path,
                                       store: S3Server, monkeypatch: pytest.MonkeyPatch
                                       ) -> None:
    for k, v in {**CREDENTIALS, "AWS_ENDPOINT_URL": store.endpoint}.items():
        monkeypatch.setenv(k, v)
    fed = "s3://fed/codecs"
    lines = _run(fed, tmp_path, keys, example_logs, "int8")
    _check(fed, tmp_path, lines, "int8", keys / "cloud.key")
    c = store.client()
    assert not c.list_multipart_uploads(Bucket="fed").get("Uploads")


def test_the_cloud_refuses_a_contribution_of_another_codec(tmp_path: Path,
                                                           example_logs: Path) -> None:
    g0 = tmp_path / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
         "--input-size", "32x32", "--out", str(g0)])
    e = tmp_path / "e.fedrc"
    ingest([example_logs / "city-a"], g0, e, IngestOptions(
        "A", TrainConfig((32, 32), local_steps=1), state_dir=tmp_path / "s",
        compress=parse_codec("f16")))
    sha = _sha(g0.read_bytes())
    cur = Current(0, g0, sha, 0.0)
    federation = CodecRecord.from_json(parse_codec("int8").record())
    out = _precheck(Contribution("A", e, e.stat().st_size), cur, g0.stat().st_size, None,
                    read_header(g0).strategy, federation)
    assert out is not None and out.status == "refused" and out.kind == "invalid"
    assert "codec f16 is not this federation's (int8:block=256" in (out.reason or "")
    # the same contribution to a federation of its own codec passes the precheck, though
    # it is under a third of the global's size
    ok = _precheck(Contribution("A", e, e.stat().st_size), cur, g0.stat().st_size, None,
                   read_header(g0).strategy,
                   CodecRecord.from_json(parse_codec("f16").record()))
    assert ok is None
