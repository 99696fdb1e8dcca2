"""Compressed contributions and globals (issue 46; formats/codecs.md §4-§5): an edge's
contribution decoded from the spec alone (numpy on the safetensors bytes) equals what the
merge reads; error feedback's carry is what the encoding dropped of the exact update; the
merge of compressed edges is the merge of their decoded values; a global rebuilt from the
round before and its delta has the cloud's sha256; every malformed input refused, naming
the file and the stored tensor; the decoded view read in pieces at the merge's piece size
and its boundaries."""

from __future__ import annotations

import hashlib
import json
import math
import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from fedrc_edge.cli import main
from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.cloud.downlink import publish_global
from fedrc_edge.codecs import CodecError, parse_codec
from fedrc_edge.edge.edge_round import IngestOptions, ingest
from fedrc_edge.edge.training import TrainConfig
from fedrc_edge.errors import FedrcError, UsageError
from fedrc_edge.formats.checkpoint import load_all, open_checkpoint, write_checkpoint
from fedrc_edge.formats.compressed import DecodedFile, open_decoded
from fedrc_edge.formats.global_delta import rebuild_global
from fedrc_edge.formats.safetensors_io import SafetensorsFile, write_file

from .test_codecs import read_raw

SIDE = "__fedrc_codec__/"
CHUNK = 1 << 18  # the merge's piece, in elements (cloud/streaming.py)


BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def spec_encoded(name: str, dtype: np.dtype) -> bool:
    """formats/codecs.md §1: float32 parameters and parameter state; BatchNorm buffers and
    integers stored whole."""
    return dtype == np.float32 and name.rsplit(".", 1)[-1] not in BUFFERS


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def spec_value(raw: dict[str, np.ndarray], params: Mapping[str, object], codec: str, name: str,
               base: np.ndarray) -> np.ndarray:
    """formats/codecs.md: value = base + decode(stored), in float32, vectorised."""
    n = base.size
    side = f"{SIDE}{name}/"
    if codec in ("f16", "bf16"):
        d = raw[name].astype(np.float32)
    elif codec == "int8":
        block = int(params["block"])  # type: ignore[call-overload]
        s = raw[side + "scales"]
        assert len(s) == math.ceil(n / block)
        d = raw[name].astype(np.float32) * np.repeat(s, block)[:n]
    else:
        idx = raw[side + "indices"].astype(np.int64)
        k = float(params["k"])  # type: ignore[arg-type]
        assert len(idx) == (0 if n == 0 else min(n, max(1, math.ceil(k * n))))
        assert np.all(np.diff(idx) > 0) and (not len(idx) or (idx[0] >= 0 and idx[-1] < n))
        v = raw[name].astype(np.float32)
        if params["values"] == "int8":
            v = v * raw[side + "scale"][0]
        d = np.zeros(n, dtype=np.float32)
        d[idx] = v
    return (base.reshape(-1).astype(np.float32) + d).reshape(base.shape)


def _edge(tmp_path: Path, logs: Path, g: Path, codec: str | None, name: str = "a",
          city: str = "city-a", state: str | None = None) -> Path:
    out = tmp_path / f"{name}-{(codec or 'none').replace(':', '_')}.fedrc"
    ingest([logs / city], g, out, IngestOptions(
        name, TrainConfig((32, 32), local_steps=2), seed=3,
        state_dir=tmp_path / (state or f"state-{name}-{codec}"),
        compress=None if codec is None else parse_codec(codec)))
    return out


@pytest.mark.parametrize("codec", ["f16", "bf16", "int8", "int8:block=7", "topk:k=0.01",
                                   "topk:k=0.05,values=int8"])
def test_contribution_decoded_from_the_spec_alone(tmp_path: Path, example_logs: Path,
                                                  g0: Path, codec: str) -> None:
    e = _edge(tmp_path, example_logs, g0, codec)
    raw = read_raw(e)
    head = json.loads(json.loads(e.read_bytes()[8:8 + struct.unpack("<Q", e.read_bytes()[:8])[0]]
                                 )["__metadata__"]["fedrc"])
    c = parse_codec(codec)
    assert head["codec"] == {"name": c.name, "params": c.record_params()}
    base = {k: v.numpy() for k, v in load_file(str(g0)).items()}
    with open_checkpoint(g0) as b, open_checkpoint(e) as ck:
        view = open_decoded(ck, b)
        for t in view.file.tensors:
            got = view.read(t.name).numpy()
            if not spec_encoded(t.name, got.dtype):
                assert np.array_equal(got, raw[t.name])  # stored whole: buffers, counters
                continue
            start = base.get(t.name, np.zeros(got.shape, dtype=np.float32))
            want = spec_value(raw, head["codec"]["params"], c.name, t.name, start)
            assert np.array_equal(got, want), t.name
    assert not any(k.startswith(SIDE) for k in (t.name for t in view.file.tensors))


def test_error_feedback_keeps_what_the_encoding_dropped(tmp_path: Path, example_logs: Path,
                                                        g0: Path) -> None:
    # the same training (same seed, same base) stored whole and as top-k: what top-k's
    # decode lacks of the exact update is in the state folder's carry
    exact = _edge(tmp_path, example_logs, g0, None)
    sparse = _edge(tmp_path, example_logs, g0, "topk:k=0.01", state="st")
    carry_files = list((tmp_path / "st").rglob("carry-*.safetensors"))
    assert len(carry_files) == 1
    carry = load_file(str(carry_files[0]))
    ex, base = load_file(str(exact)), load_file(str(g0))
    with open_checkpoint(g0) as b, open_checkpoint(sparse) as ck:
        view = open_decoded(ck, b)
        checked = 0
        for name, left in carry.items():
            t = name.split(".", 1)[1]
            d = ex[t].float() - base[t].float()
            decoded = view.read(t).float() - base[t].float()
            assert torch.allclose(decoded + left, d, atol=1e-6), t
            checked += 1
    assert checked > 50


# every path the merge takes through compressed edges: the weighted mean decoding each edge
# as it adds it (int8), the mean of top-k's changes without dense values, FedDyn's sums of
# its own (top-k decoded densely), and the robust rules' rows decoded together
MERGE_PATHS = [("int8", "fedrc", None, "lazy"), ("topk:k=0.01", "fedrc", None, "changes"),
               ("topk:k=0.01", "feddyn", None, "lazy"), ("int8", "fedrc", "median", "rows"),
               ("topk:k=0.01,values=int8", "fedrc", "clip", "rows"),
               ("int8", "fedrc", None, "ahead")]  # with a reader thread: decoded ahead


@pytest.mark.parametrize(("codec", "strategy", "rule", "path"), MERGE_PATHS)
def test_merge_of_compressed_edges_is_the_merge_of_their_values(
        tmp_path: Path, example_logs: Path, monkeypatch: pytest.MonkeyPatch, codec: str,
        strategy: str, rule: str | None, path: str) -> None:
    from dataclasses import replace

    from fedrc_edge.cloud import streaming
    from fedrc_edge.strategies.base import WeightedMean
    from fedrc_edge.strategies.robust import make_robust

    taken: set[str] = set()
    for name, cls, method in (("lazy", streaming._Lazy, "value"),
                              ("rows", streaming._Rows, "decode"),
                              ("ahead", streaming._Rows, "decode_measured"),
                              ("changes", WeightedMean, "add_changed")):
        def spy(*a: object, _f: object = getattr(cls, method), _n: str = name) -> object:
            taken.add(_n)
            return _f(*a)  # type: ignore[operator]
        monkeypatch.setattr(cls, method, spy)

    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--strategy", strategy, "--compress", codec,
                 "--out", str(g0)]) == 0
    edges = [_edge(tmp_path, example_logs, g0, codec, n, city)
             for n, city in (("a", "city-a"), ("b", "city-b"))]
    plain = []
    c = parse_codec(codec)
    base = {k: v.numpy() for k, v in load_file(str(g0)).items()}
    for e in edges:  # each edge's decoded values from the spec, written whole
        raw = read_raw(e)
        header, _ = load_all(e)
        values = {}
        for name in (n for n in raw if not n.startswith(SIDE)):
            # a state tensor the base lacks is a delta from zero (§1)
            param = name.split(".", 2)[2] if name.startswith("__fedrc__.") else name
            g = base.get(name, np.zeros_like(base[param]))
            if not spec_encoded(param, base[param].dtype):
                values[name] = torch.from_numpy(raw[name].copy())
            else:
                values[name] = torch.from_numpy(spec_value(raw, c.record_params(), c.name,
                                                           name, g))
        p = tmp_path / f"plain-{e.name}"
        write_checkpoint(p, replace(header, codec=None), values, force=True)
        plain.append(p)
    whole_base = tmp_path / "g0-whole.fedrc"
    head0, t0 = load_all(g0)
    write_checkpoint(whole_base, replace(head0, codec=None), t0, force=True)
    robust = None if rule is None else make_robust(rule, {"clip_factor": 3.0}
                                                   if rule == "clip" else {})
    a = merge(edges, tmp_path / "g1.fedrc", MergeOptions(
        base_path=g0, robust=robust, prefetch=1 if path == "ahead" else 0))
    b = merge(plain, tmp_path / "g1-plain.fedrc", MergeOptions(
        base_path=_same_bytes_but_codec(g0, whole_base, plain), robust=robust))
    ta, tb = load_file(a.path), load_file(b.path)
    assert taken == {path}  # the compressed edges' path (the whole ones take none)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k
    assert a.header.codec is not None and a.header.codec.name == c.name
    # the merged global names each edge by the sha256 of its file as stored
    assert {x.sha256 for x in a.header.children} == {_sha(e) for e in edges}


def _same_bytes_but_codec(g0: Path, whole: Path, plain: list[Path]) -> Path:
    """The base the whole-value edges name: their headers keep the compressed edges' base
    sha256 (g0's), so g0 itself is their base; its codec record names the edges' codec,
    which the whole-value edges (codec none) do not have: merged against the base copy
    that records none, whose sha256 they are re-pointed to."""
    from dataclasses import replace

    sha = _sha(whole)
    for p in plain:
        header, tensors = load_all(p)
        assert header.base is not None
        write_checkpoint(p, replace(header, base=replace(header.base, sha256=sha)), tensors,
                         force=True)
    return whole


@pytest.mark.parametrize("codec", ["int8", "topk:k=0.01", "bf16"])
def test_global_rebuilt_from_the_delta_has_the_clouds_sha256(tmp_path: Path,
                                                             example_logs: Path, g0: Path,
                                                             codec: str) -> None:
    c = parse_codec(codec)
    g, carry = g0, None
    for r in (1, 2):
        (tmp_path / f"r{r}").mkdir()
        edges = [_edge(tmp_path / f"r{r}", example_logs, g, codec, n, city, state=f"../s{n}")
                 for n, city in (("a", "city-a"), ("b", "city-b"))]
        merged = merge(edges, tmp_path / f"m{r}.fedrc", MergeOptions(base_path=g))
        nxt, delta = tmp_path / f"g{r}.fedrc", tmp_path / f"d{r}.fedrc"
        dl = publish_global(merged.path, g, _sha(g), nxt, delta, c, carry,
                            tmp_path / f"carry{r}.safetensors")
        carry = tmp_path / f"carry{r}.safetensors"
        rebuilt = tmp_path / f"rebuilt{r}.fedrc"
        rec = rebuild_global(delta, g, rebuilt)
        assert _sha(rebuilt) == _sha(nxt) == dl.global_.sha256 == rec.global_sha256
        if c.name == "int8":  # about a quarter of the whole global
            assert delta.stat().st_size < nxt.stat().st_size / 3.5
        g = nxt
    # round 2's delta against round 0's global: refused, nothing left behind
    with pytest.raises(FedrcError, match="promises"):
        rebuild_global(tmp_path / "d2.fedrc", g0, tmp_path / "wrong.fedrc")
    assert not (tmp_path / "wrong.fedrc").exists()


def test_a_tampered_delta_is_refused(tmp_path: Path, example_logs: Path, g0: Path) -> None:
    edges = [_edge(tmp_path, example_logs, g0, "int8")]
    merged = merge(edges, tmp_path / "m.fedrc", MergeOptions(base_path=g0))
    c = parse_codec("int8")
    publish_global(merged.path, g0, _sha(g0), tmp_path / "g1.fedrc", tmp_path / "d1.fedrc", c,
                   None, tmp_path / "carry.safetensors")
    tensors = load_file(str(tmp_path / "d1.fedrc"))
    with SafetensorsFile(tmp_path / "d1.fedrc") as f:
        meta = dict(f.metadata)
    name = next(k for k in tensors if k.endswith("scales"))
    tensors[name] = tensors[name] * 2
    save_file(tensors, str(tmp_path / "bad.fedrc"), metadata=meta)
    with pytest.raises(FedrcError, match="promises"):
        rebuild_global(tmp_path / "bad.fedrc", g0, tmp_path / "out.fedrc")
    tensors[name] = torch.zeros_like(tensors[name])
    save_file(tensors, str(tmp_path / "bad0.fedrc"), metadata=meta)
    with pytest.raises(CodecError) as err:
        rebuild_global(tmp_path / "bad0.fedrc", g0, tmp_path / "out.fedrc")
    assert err.value.kind == "scale" and err.value.field == name
    assert not (tmp_path / "out.fedrc").exists()


def _rewrite(src: Path, dst: Path, change: dict[str, torch.Tensor | None]) -> Path:
    tensors = load_file(str(src))
    with SafetensorsFile(src) as f:
        meta = dict(f.metadata)
    for k, v in change.items():
        if v is None:
            tensors.pop(k)
        else:
            tensors[k] = v
    save_file(tensors, str(dst), metadata=meta)
    return dst


def test_malformed_contributions_are_refused_naming_edge_and_field(
        tmp_path: Path, example_logs: Path, g0: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    e = _edge(tmp_path, example_logs, g0, "topk:k=0.01")
    t = load_file(str(e))
    ikey = next(k for k in t if k.endswith("/indices") and t[k].numel() > 2)
    idx = t[ikey].clone()
    bad = {"out-of-range": idx.clone().index_fill_(0, torch.tensor([len(idx) - 1]), 1 << 30),
           "unsorted": idx.flip(0).contiguous(), "count": idx[:-1].contiguous()}
    rep = idx.clone()
    rep[1] = rep[0]
    bad["repeated"] = rep
    for kind, value in bad.items():
        p = _rewrite(e, tmp_path / f"{kind}.fedrc", {ikey: value})
        with pytest.raises(CodecError) as err:
            merge([p], tmp_path / f"g-{kind}.fedrc", MergeOptions(base_path=g0))
        assert err.value.kind == kind and err.value.field == ikey
        assert str(p) in str(err.value)
        assert not (tmp_path / f"g-{kind}.fedrc").exists()
    # one error line and exit 3 through the command line
    assert main(["merge", str(tmp_path / "unsorted.fedrc"), "--base", str(g0),
                 "--out", str(tmp_path / "cli.fedrc")]) == 3
    err_lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("error:")]
    assert len(err_lines) == 1 and ikey in err_lines[0] and "unsorted.fedrc" in err_lines[0]
    # a side tensor no encoded tensor accounts for
    stray = _rewrite(e, tmp_path / "stray.fedrc", {f"{SIDE}nothing.weight/indices":
                                                   torch.zeros(1, dtype=torch.int32)})
    with pytest.raises(CodecError, match="side tensor") as err:
        merge([stray], tmp_path / "g.fedrc", MergeOptions(base_path=g0))
    assert err.value.kind == "layout"
    # without the base the delta is taken against, a compressed edge cannot be merged
    with pytest.raises(FedrcError, match="needs --base"):
        merge([e], tmp_path / "g.fedrc")


def test_the_federations_codec_is_the_bases(tmp_path: Path, example_logs: Path) -> None:
    g = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--compress", "int8:block=128", "--out",
                 str(g)]) == 0
    with open_checkpoint(g) as ck:
        assert ck.header.codec is not None and ck.header.codec.text() == "int8:block=128"
    # ingest takes the base's codec; another one is a contradiction (exit 2)
    e = _edge(tmp_path, example_logs, g, None)
    with open_checkpoint(e) as ck:
        assert ck.header.codec is not None and ck.header.codec.text() == "int8:block=128"
    with pytest.raises(UsageError, match="contradicts the federation's codec"):
        _edge(tmp_path, example_logs, g, "topk")
    # a contribution of another codec (a base recording none, edges that differ)
    plain = tmp_path / "plain-g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(plain)]) == 0
    a = _edge(tmp_path, example_logs, plain, "int8", "a")
    b = _edge(tmp_path, example_logs, plain, "f16", "b", "city-b")
    with pytest.raises(FedrcError, match="is not this federation's"):
        merge([a, b], tmp_path / "g1.fedrc", MergeOptions(base_path=plain))
    with pytest.raises(FedrcError, match="codec int8:block=256 is not this federation's"):
        merge([a], tmp_path / "g1.fedrc", MergeOptions(base_path=g))
    # a lossy codec keeps its carry in the state folder: it needs one
    with pytest.raises(UsageError, match="needs --state-dir"):
        ingest([example_logs / "city-a"], plain, tmp_path / "x.fedrc", IngestOptions(
            "a", TrainConfig((32, 32), local_steps=1), compress=parse_codec("int8")))


@pytest.mark.parametrize("codec", ["int8", "topk:k=0.001,values=int8", "f16"])
def test_decoded_view_in_pieces_at_the_chunk_boundaries(tmp_path: Path, codec: str) -> None:
    # tensors of 0, 1, CHUNK - 1, CHUNK, CHUNK + 1 and 2 CHUNK + 3 values, read as the merge
    # reads them (pieces of CHUNK values) and at odd offsets, against the spec's decode
    gen = torch.Generator().manual_seed(0)
    sizes = [0, 1, CHUNK - 1, CHUNK, CHUNK + 1, 2 * CHUNK + 3]
    base = {f"l{i}.weight": torch.randn(n, generator=gen) for i, n in enumerate(sizes)}
    value = {k: v + 0.01 * torch.randn(v.shape, generator=gen) for k, v in base.items()}
    c = parse_codec(codec)
    from fedrc_edge.formats.compressed import encode_update

    stored, _ = encode_update(c, value, base, {})
    write_file(tmp_path / "base.safetensors", base, {}, force=True)
    write_file(tmp_path / "edge.safetensors", stored, {}, force=True)
    raw = read_raw(tmp_path / "edge.safetensors")
    with SafetensorsFile(tmp_path / "base.safetensors") as b, \
            SafetensorsFile(tmp_path / "edge.safetensors") as r:
        view = DecodedFile(r, c, b, "edge")
        for name, n in zip(base, sizes, strict=True):
            info = view.by_name[name]
            assert (info.dtype, info.shape, info.nbytes) == ("F32", (n,), 4 * n)
            want = spec_value(raw, c.record_params(), c.name, name, base[name].numpy())
            pieces = [view.read_bytes(info, 4 * a, 4 * min(n, a + CHUNK))
                      for a in range(0, max(n, 1), CHUNK)]
            got = np.frombuffer(b"".join(pieces), dtype=np.float32)
            assert np.array_equal(got, want), (name, n)
            if n > 2:
                odd = view.read_bytes(info, 4, 4 * (n - 1))
                assert np.array_equal(np.frombuffer(bytes(odd), dtype=np.float32),
                                      want[1:-1])


@pytest.mark.parametrize("record", [{"name": "zstd", "params": {}},
                                    {"name": "int8", "params": {"block": 0}},
                                    {"name": "topk", "params": {"k": 0.01, "level": 3}}])
def test_an_unknown_codec_or_parameter_in_a_file_is_bad_input(
        tmp_path: Path, example_logs: Path, g0: Path, record: dict[str, object],
        capsys: pytest.CaptureFixture[str]) -> None:
    from dataclasses import replace

    from fedrc_edge.formats.header import CodecRecord

    e = _edge(tmp_path, example_logs, g0, "int8")
    header, tensors = load_all(e)
    bad = tmp_path / "bad.fedrc"
    write_checkpoint(bad, replace(header, codec=CodecRecord.from_json(record)), tensors,
                     force=True)
    assert main(["merge", str(bad), "--base", str(g0), "--out", str(tmp_path / "g.fedrc")]) == 3
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("error:")]
    assert len(err) == 1 and "bad.fedrc" in err[0] and "codec" in err[0], err
