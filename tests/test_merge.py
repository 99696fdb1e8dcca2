"""`merge`: cloud aggregation over edge checkpoints, and its refusals."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import safetensors.torch
import torch

from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.errors import FedrcError
from fedrc_edge.files.atomic import sha256_file
from fedrc_edge.formats.checkpoint import load_all, read_header, write_checkpoint

from .helpers import header, model_tensors, write_edge

CONV = "classifier.weight"
RUNNING = "decoder.1.1.running_var"
COUNTER = "decoder.1.1.num_batches_tracked"


def _fedrc_from_the_paper(kids: list[tuple[int, float, float]]
                          ) -> tuple[list[float], list[float], tuple[int, float, float]]:
    """Eqs. 9, 14, 15 written out from DESIGN.md, for (n, mu, var) children."""
    n = sum(k[0] for k in kids)
    mu = sum(k[0] * k[1] for k in kids) / n
    var = sum(k[0] ** 2 * k[2] for k in kids) / n ** 2
    d = [0.25 * (m - mu) ** 2 / (v + var) + 0.5 * math.log((v + var) / (2 * math.sqrt(v * var)))
         for _, m, v in kids]
    inv = [1 / x for x in d]
    return [x / sum(inv) for x in inv], d, (n, mu, var)


def _tensors(scale: float) -> dict[str, torch.Tensor]:
    return model_tensors(scale)


def _edges(tmp_path: Path, specs: list[tuple[str, float, int, float, float]]) -> list[Path]:
    return [write_edge(tmp_path / f"{i}.fedrc", _tensors(s), ident=i, n=n, mean=m, var=v)
            for i, s, n, m, v in specs]


def test_fedrc_weighted_average_and_header(tmp_path: Path) -> None:
    # b holds 14 of 29 frames: under the others' 15, so its n is not held (plausibility)
    edges = _edges(tmp_path, [("a", 1.0, 10, 100.0, 40.0), ("b", 3.0, 14, 60.0, 20.0),
                              ("c", 2.0, 5, 90.0, 80.0)])
    res = merge(edges, tmp_path / "g.fedrc")
    header, tensors = load_all(tmp_path / "g.fedrc")
    header = header.to_json()
    kids = [(10, 100.0, 40.0), (14, 60.0, 20.0), (5, 90.0, 80.0)]
    weights, distances, parent = _fedrc_from_the_paper(kids)
    expect = math.fsum(w * s for w, s in zip(weights, [1.0, 3.0, 2.0], strict=True))
    assert torch.allclose(tensors[CONV], torch.full((11, 64, 1, 1), expect))
    assert torch.allclose(tensors[RUNNING], torch.full((64,), 2 * expect))
    assert int(tensors[COUNTER]) == 30  # counters: maximum, not averaged
    assert [c["weight"] for c in header["children"]] == pytest.approx(weights, rel=1e-12)
    assert [c["proportion"] for c in header["children"]] == [10 / 29, 14 / 29, 5 / 29]
    assert [c["distance"] for c in header["children"]] == pytest.approx(distances, rel=1e-12)
    assert [c["sha256"] for c in header["children"]] == [sha256_file(p) for p in edges]
    assert (header["stats"]["n"], header["stats"]["mean"], header["stats"]["var"]) == \
        pytest.approx(parent, rel=1e-12)
    assert header["round"] == 1 and header["kind"] == "global"
    assert res.sha256 == sha256_file(tmp_path / "g.fedrc")
    official = safetensors.torch.load_file(str(tmp_path / "g.fedrc"))
    assert torch.equal(official[CONV], tensors[CONV])


def test_fedavg_is_fedrc_on_identical_children(tmp_path: Path) -> None:
    a = write_edge(tmp_path / "a.fedrc", _tensors(1.0), ident="a", n=7, mean=90.0, var=30.0)
    b = write_edge(tmp_path / "b.fedrc", _tensors(5.0), ident="b", n=7, mean=90.0, var=30.0)
    fa = write_edge(tmp_path / "fa.fedrc", _tensors(1.0), ident="a", n=7, mean=90.0, var=30.0,
                    strategy="fedavg", weighting="proportion")
    fb = write_edge(tmp_path / "fb.fedrc", _tensors(5.0), ident="b", n=7, mean=90.0, var=30.0,
                    strategy="fedavg", weighting="proportion")
    for pair, out in (([a, b], "rc.fedrc"), ([fa, fb], "avg.fedrc")):
        _, t = load_all(merge(pair, tmp_path / out).path)
        assert torch.equal(t[CONV], torch.full((11, 64, 1, 1), 3.0))  # (1 + 5) / 2
        assert torch.equal(t[RUNNING], torch.full((64,), 6.0))  # (2 + 10) / 2
        assert int(t[COUNTER]) == 50  # the maximum of 10 and 50


def test_order_of_arguments_does_not_matter(tmp_path: Path) -> None:
    edges = _edges(tmp_path, [("a", 1.0, 10, 100.0, 40.0), ("b", 3.0, 30, 60.0, 20.0)])
    _, t1 = load_all(merge(edges, tmp_path / "g1.fedrc").path)
    _, t2 = load_all(merge(edges[::-1], tmp_path / "g2.fedrc").path)
    assert all(torch.equal(t1[k], t2[k]) for k in t1)


def _refused(tmp_path: Path, edges: list[Path], match: str) -> None:
    out = tmp_path / "out.fedrc"
    with pytest.raises(FedrcError, match=match):
        merge(edges, out)
    assert not out.exists()
    assert not list(tmp_path.glob(".out.fedrc.*"))


def test_refuses_different_bases(tmp_path: Path) -> None:
    a = write_edge(tmp_path / "a.fedrc", _tensors(1.0), ident="a")
    b = write_edge(tmp_path / "b.fedrc", _tensors(1.0), ident="b", base_sha="1" * 64)
    _refused(tmp_path, [a, b], "different base")


def test_refuses_duplicate_ids(tmp_path: Path) -> None:
    a = write_edge(tmp_path / "a.fedrc", _tensors(1.0), ident="a")
    b = write_edge(tmp_path / "b.fedrc", _tensors(2.0), ident="a")
    _refused(tmp_path, [a, b], "duplicate edge id")


def test_refuses_shape_and_dtype_mismatch(tmp_path: Path) -> None:
    a = write_edge(tmp_path / "a.fedrc", _tensors(1.0), ident="a")
    t = _tensors(1.0)
    t[CONV] = torch.zeros(64, 11, 1, 1)
    b = write_edge(tmp_path / "b.fedrc", t, ident="b")
    _refused(tmp_path, [a, b], "shape \\[64, 11, 1, 1\\], model 'deeplabv3plus-tiny' has")
    t = _tensors(1.0)
    t[CONV] = t[CONV].double()
    c = write_edge(tmp_path / "c.fedrc", t, ident="c")
    _refused(tmp_path, [a, c], "shapes or dtypes differ")
    t = _tensors(1.0)
    t["extra"] = torch.zeros(1)
    d = write_edge(tmp_path / "d.fedrc", t, ident="d")
    _refused(tmp_path, [a, d], "'extra': is not a tensor of model")
    t = _tensors(1.0)
    del t[CONV]
    e = write_edge(tmp_path / "e.fedrc", t, ident="e")
    _refused(tmp_path, [a, e], "'classifier.weight': missing")


def test_refuses_other_models(tmp_path: Path) -> None:
    a = write_edge(tmp_path / "a.fedrc", _tensors(1.0), ident="a")
    b = write_edge(tmp_path / "b.fedrc", _tensors(1.0), ident="b",
                   model={"name": "deeplabv3plus-resnet18", "num_classes": 11,
                          "label_space": "camvid11", "input_size": [64, 96]})
    _refused(tmp_path, [a, b], "model")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("name", [CONV, "decoder.1.1.running_mean"])
@pytest.mark.parametrize("with_base", [False, True])
def test_refuses_non_finite_values(tmp_path: Path, value: float, name: str,
                                   with_base: bool) -> None:
    """A NaN or an infinity in one edge, in a parameter or a BatchNorm buffer, with or
    without a base, is refused naming that edge and tensor, and nothing is written."""
    bh = header(kind="global", ident="cloud")
    bh.update(round=0, base=None, stats=None, children=[])
    base = tmp_path / "g0.fedrc"
    sha = write_checkpoint(base, bh, _tensors(0.5), force=True).sha256
    a = write_edge(tmp_path / "a.fedrc", _tensors(1.0), ident="a", base_sha=sha)
    t = _tensors(1.0)
    t[name].view(-1)[3] = value
    b = write_edge(tmp_path / "b.fedrc", t, ident="b", base_sha=sha)
    out = tmp_path / "out.fedrc"
    with pytest.raises(FedrcError, match=f"b.fedrc: tensor '{name}' has non-finite values"):
        merge([a, b], out, MergeOptions(base_path=base if with_base else None))
    assert not out.exists()
    assert not list(tmp_path.glob(".out.fedrc.*"))


def test_a_finite_value_whose_norm_overflows_is_merged(tmp_path: Path) -> None:
    """3e30 squared overflows float32's dot product (the update norm is infinite), yet the
    value is finite: the weighted mean (float64) is checked instead, and the merge keeps
    it."""
    t = _tensors(1.0)
    t[CONV][0, 0] = 3e30
    huge = write_edge(tmp_path / "h.fedrc", t, ident="e0")
    merge([huge], tmp_path / "g.fedrc")
    assert float(load_all(tmp_path / "g.fedrc")[1][CONV][0, 0]) == pytest.approx(3e30)


@pytest.mark.parametrize("rule", ["median", "trimmed-mean"])
def test_coordinatewise_rules_refuse_non_finite_values_and_order_huge_ones(
        tmp_path: Path, rule: str) -> None:
    """A median or trimmed-mean merge sums no weighted mean to check, so the update norms
    tell: a NaN (with a base) or an infinity (without) in one edge is refused, naming it;
    a finite value so large that float32's dot product overflows is not (one edge, whose
    centre is itself: no screen over other edges' norms to stop it)."""
    from fedrc_edge.strategies.robust import make_robust

    bh = header(kind="global", ident="cloud")
    bh.update(round=0, base=None, stats=None, children=[])
    base = tmp_path / "g0.fedrc"
    sha = write_checkpoint(base, bh, _tensors(0.5), force=True).sha256
    edges = [write_edge(tmp_path / f"{i}.fedrc", _tensors(1.0 + i), ident=f"e{i}",
                        base_sha=sha) for i in range(3)]
    for value, with_base in ((float("nan"), True), (float("inf"), False)):
        t = _tensors(1.0)
        t[CONV][0, 0] = value
        bad = write_edge(tmp_path / "bad.fedrc", t, ident="e1", base_sha=sha)
        opts = MergeOptions(robust=make_robust(rule, {}),
                            base_path=base if with_base else None)
        with pytest.raises(FedrcError, match=f"bad.fedrc: tensor '{CONV}' has non-finite"):
            merge([edges[0], bad, edges[2]], tmp_path / "g.fedrc", opts)
    t = _tensors(1.0)
    t[CONV][0, 0] = 3e30
    huge = write_edge(tmp_path / "h.fedrc", t, ident="e0")
    merge([huge], tmp_path / "g.fedrc", MergeOptions(robust=make_robust(rule, {})))
    assert float(load_all(tmp_path / "g.fedrc")[1][CONV][0, 0]) == pytest.approx(3e30)


def test_the_base_is_hashed_from_the_reads_it_is_aggregated_from(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With --base, the base's sha256 comes from the very reads the screen's updates are
    taken from (no read of its own, so no other bytes): the right base merges; another
    global of the same round and layout is refused once its hash is known, before any
    output exists; a file without the edges' tensors is refused before a piece is read."""
    from fedrc_edge.formats.checkpoint import Checkpoint

    def no_second_read(self: Checkpoint) -> None:
        raise AssertionError(f"{self.path} read twice")

    bh = header(kind="global", ident="cloud")
    bh.update(round=0, base=None, stats=None, children=[])
    base, other = tmp_path / "g0.fedrc", tmp_path / "other.fedrc"
    sha = write_checkpoint(base, bh, _tensors(0.5), force=True).sha256
    write_checkpoint(other, bh, _tensors(0.25), force=True)
    edges = [write_edge(tmp_path / f"{i}.fedrc", _tensors(1.0 + i), ident=f"e{i}",
                        base_sha=sha) for i in range(3)]
    monkeypatch.setattr(Checkpoint, "hash_and_verify", no_second_read)
    res = merge(edges, tmp_path / "g1.fedrc", MergeOptions(base_path=base))
    assert res.header.provenance.inputs[-1].sha256 == sha256_file(base) == sha
    out = tmp_path / "g1b.fedrc"
    with pytest.raises(FedrcError, match=f"other.fedrc: is not the base .* sha256 "
                                         f"{sha256_file(other)}"):
        merge(edges, out, MergeOptions(base_path=other))
    assert not out.exists() and not list(tmp_path.glob(".g1b.fedrc.*"))
    lacking = tmp_path / "lacking.fedrc"
    t = _tensors(0.5)
    del t[CONV]
    write_checkpoint(lacking, bh, t, force=True)
    with pytest.raises(FedrcError, match=f"its tensor '{CONV}' is not theirs"):
        merge(edges, out, MergeOptions(base_path=lacking))


def test_refuses_global_and_foreign_files(tmp_path: Path) -> None:
    a = write_edge(tmp_path / "a.fedrc", _tensors(1.0), ident="a")
    g = write_edge(tmp_path / "g.fedrc", _tensors(1.0), ident="cloud", kind="global")
    _refused(tmp_path, [a, g], "merge takes edge checkpoints")
    junk = tmp_path / "junk.fedrc"
    junk.write_bytes(b"\x89PNG not a checkpoint at all")
    _refused(tmp_path, [a, junk], "not a safetensors file")


def test_refuses_existing_output_without_force(tmp_path: Path) -> None:
    edges = _edges(tmp_path, [("a", 1.0, 10, 100.0, 40.0), ("b", 3.0, 30, 60.0, 20.0)])
    out = tmp_path / "g.fedrc"
    merge(edges, out)
    before = out.read_bytes()
    with pytest.raises(FedrcError, match="--force"):
        merge(edges, out)
    assert out.read_bytes() == before
    merge(edges, out, MergeOptions(force=True))
    assert read_header(out).to_json()["round"] == 1


@pytest.mark.parametrize("mode", ["plain", "screened-signed", "median", "clip-redo"])
def test_the_reader_thread_changes_no_bit(tmp_path: Path, example_logs: Path, mode: str,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The merge with a reader thread (pieces read, hashed and decoded ahead) writes the same
    bytes as the merge that reads each piece in turn on one thread: plain, screened and
    signed against a roster, a coordinate-wise robust rule, and clip redone after its first
    pass. Pieces of 1,000 elements, so every tensor of the tiny model spans many."""
    from fedrc_edge.cli import main
    from fedrc_edge.cloud import cloud_round, streaming
    from fedrc_edge.formats.signing import load_roster, load_signing_key
    from fedrc_edge.strategies.robust import make_robust

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1767225600")
    monkeypatch.setattr(streaming, "CHUNK", 1000)  # the pass's pieces
    monkeypatch.setattr(cloud_round, "CHUNK", 1000)  # Multi-Krum's first pass
    keys = tmp_path / "keys"
    for who in ("cloud", "a", "b", "c"):
        assert main(["keys", "new", "--out", str(keys / who)]) == 0
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0), "--sign-key",
                 str(keys / "cloud.key")]) == 0
    edges = []
    for who, logs in (("a", "city-a/veh-a1"), ("b", "city-b"), ("c", "city-a/veh-a2")):
        out = tmp_path / f"{who}.fedrc"
        assert main(["ingest", str(example_logs / logs), "--base", str(g0), "--edge-id", who,
                     "--local-steps", "1", "--sign-key", str(keys / f"{who}.key"),
                     "--out", str(out)]) == 0
        edges.append(out)
    opts = {"plain": MergeOptions(),
            "screened-signed": MergeOptions(base_path=g0, roster=load_roster(keys),
                                            sign_key=load_signing_key(keys / "cloud.key")),
            "median": MergeOptions(base_path=g0, robust=make_robust("median", {})),
            "clip-redo": MergeOptions(base_path=g0, robust=make_robust(
                "clip", {"clip_factor": 1.0}))}[mode]
    shas = []
    for prefetch in (0, 2, 1):
        out = tmp_path / f"g1-{prefetch}.fedrc"
        res = merge(edges, out, replace(opts, prefetch=prefetch))
        shas.append((res.sha256, sha256_file(out)))
    assert shas[0] == shas[1] == shas[2]
    assert shas[0][0] == shas[0][1]


def _reverse_layout(path: Path) -> None:
    """Rewrite a safetensors file with its tensors' bytes in reverse order (the format
    allows any order of the data area): the same header entries, other offsets."""
    import json
    import struct

    raw = path.read_bytes()
    (hlen,) = struct.unpack("<Q", raw[:8])
    head = json.loads(raw[8:8 + hlen])
    data = raw[8 + hlen:]
    names = sorted((k for k in head if k != "__metadata__"),
                   key=lambda k: head[k]["data_offsets"][0], reverse=True)
    out, pos = [], 0
    for k in names:
        a, b = head[k]["data_offsets"]
        out.append(data[a:b])
        head[k]["data_offsets"] = [pos, pos + b - a]
        pos += b - a
    text = json.dumps(head).encode()
    text += b" " * (-(8 + len(text)) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + b"".join(out))


def test_reused_read_buffers_hash_and_merge_every_piece(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Pieces are read into a few buffers an edge, reused in turn: with pieces of 1,000
    elements (every buffer reused hundreds of times), every edge's recorded sha256 is the
    file's, one edge laid out differently (hashed by a read of its own) among them, and
    every tensor is the mean of the edges' tensors (load_all, float64) with FedRC's weights
    written out from the paper."""
    from fedrc_edge.cloud import streaming
    from fedrc_edge.formats.checkpoint import open_checkpoint

    monkeypatch.setattr(streaming, "CHUNK", 1000)
    gen = torch.Generator().manual_seed(5)
    edges = []
    for i, (n, m, v) in enumerate([(10, 100.0, 40.0), (26, 60.0, 20.0), (5, 90.0, 80.0),
                                   (12, 70.0, 30.0)]):
        tensors = {k: torch.rand(t.shape, generator=gen) if t.is_floating_point() else t
                   for k, t in _tensors(1.0).items()}
        edges.append(write_edge(tmp_path / f"{i}.fedrc", tensors, ident=f"e{i}", n=n, mean=m,
                                var=v))
    _reverse_layout(edges[2])
    with open_checkpoint(edges[0]) as a, open_checkpoint(edges[2]) as c:
        assert [t.name for t in a.file.tensors] != [t.name for t in c.file.tensors]
    merge(edges, tmp_path / "g.fedrc", MergeOptions(max_weight=1.0))
    header, merged = load_all(tmp_path / "g.fedrc")
    assert [c.sha256 for c in header.children] == [sha256_file(p) for p in edges]
    weights, _, _ = _fedrc_from_the_paper([(10, 100.0, 40.0), (26, 60.0, 20.0),
                                           (5, 90.0, 80.0), (12, 70.0, 30.0)])
    inputs = [load_all(p)[1] for p in edges]
    for name, got in merged.items():
        if got.is_floating_point():
            want = sum(w * t[name].double() for w, t in zip(weights, inputs, strict=True))
            assert torch.allclose(got.double(), want, rtol=1e-6, atol=1e-7), name



def _signed_edges(tmp_path: Path) -> tuple[list[Path], Path]:
    """Three edges, each signed by its own key in ``tmp_path/keys`` (the roster)."""
    from fedrc_edge.formats.signing import load_signing_key, new_key_pair

    keys = tmp_path / "keys"
    keys.mkdir()
    edges = []
    for i, ident in enumerate(("a", "b", "c")):
        new_key_pair(keys / ident)
        p = tmp_path / f"{ident}.fedrc"
        write_checkpoint(p, header(ident=ident, n=10 + i, mean=90.0 + 5 * i, var=40.0 + i),
                         _tensors(1.0 + i), force=True,
                         sign_key=load_signing_key(keys / f"{ident}.key"))
        edges.append(p)
    return edges, keys


def test_the_reading_thread_hashes_when_the_hashing_thread_is_behind(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the hashing thread slowed (1 ms an update), the merge's reading thread hashes
    pieces too: each signed edge's recorded sha256 is still its file's (hashlib over the
    bytes), every signature verifies, and the merged bytes are the unslowed merge's."""
    import hashlib
    import threading
    import time

    from fedrc_edge.cloud import streaming
    from fedrc_edge.formats.signing import load_roster

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1767225600")
    monkeypatch.setattr(streaming, "CHUNK", 1000)
    edges, keys = _signed_edges(tmp_path)
    merge(edges, tmp_path / "fast.fedrc", MergeOptions(roster=load_roster(keys)))
    update, by = streaming._update, []

    def slowed(hs: object, parts: list[memoryview]) -> None:
        by.append(threading.current_thread().name)
        if by[-1] == "fedrc-merge-hashing":
            time.sleep(0.001)
        update(hs, parts)

    monkeypatch.setattr(streaming, "_update", slowed)
    out = tmp_path / "slowed.fedrc"
    merge(edges, out, MergeOptions(roster=load_roster(keys)))
    assert "MainThread" in by and "fedrc-merge-hashing" in by
    assert [c.sha256 for c in read_header(out).children] == [
        hashlib.sha256(p.read_bytes()).hexdigest() for p in edges]
    assert out.read_bytes() == (tmp_path / "fast.fedrc").read_bytes()


def test_small_pieces_hashed_together_change_no_digest(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Pieces under ``SMALL`` bytes are hashed with the edge's next piece or once they add
    up to it: with none held (0), pieces of exactly the bound not held (4,000 bytes: 1,000
    float32 elements), flushed by size every few pieces (12,000) and every piece held until
    the end (2^40), each signed edge's recorded sha256 is the file's (hashlib), every
    signature verifies, and the merged bytes are the same."""
    from fedrc_edge.cloud import streaming
    from fedrc_edge.formats.signing import load_roster

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1767225600")
    monkeypatch.setattr(streaming, "CHUNK", 1000)
    edges, keys = _signed_edges(tmp_path)
    merged = []
    for small in (0, 4000, 12_000, 1 << 40):
        monkeypatch.setattr(streaming, "SMALL", small)
        out = tmp_path / f"g-{small}.fedrc"
        merge(edges, out, MergeOptions(roster=load_roster(keys)))
        assert [c.sha256 for c in read_header(out).children] == [sha256_file(p)
                                                                 for p in edges], small
        merged.append(out.read_bytes())
    assert merged[1:] == merged[:1] * 3
