"""Update codecs (issue 46; formats/codecs.md): each encoding decoded from the spec alone
(numpy on the safetensors bytes, no torch, no tool code) and compared with the tool's
decode; hand computations; sizes at the block's boundaries; error feedback's algebra;
every malformed stored form refused with its kind and the stored tensor's name."""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from fedrc_edge.codecs import CODECS, CodecError, parse_codec, side_name
from fedrc_edge.errors import FedrcError, UsageError

SPEC_DTYPES = {"F32": np.float32, "F16": np.float16, "I8": np.int8, "I32": np.int32,
               "I64": np.int64}


def read_raw(path: Path) -> dict[str, np.ndarray]:
    """safetensors as its own spec says: an 8-byte little-endian header length, a JSON
    header of dtype, shape and byte offsets, the data; BF16 read as the upper half of
    float32."""
    blob = path.read_bytes()
    (hlen,) = struct.unpack("<Q", blob[:8])
    head = json.loads(blob[8:8 + hlen])
    data = blob[8 + hlen:]
    out = {}
    for name, rec in head.items():
        if name == "__metadata__":
            continue
        a, b = rec["data_offsets"]
        raw = data[a:b]
        if rec["dtype"] == "BF16":
            bits = np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16
            out[name] = bits.view(np.float32).reshape(rec["shape"])
        else:
            out[name] = np.frombuffer(raw, dtype=SPEC_DTYPES[rec["dtype"]]).reshape(
                rec["shape"])
    return out


def spec_decode(codec: str, params: Mapping[str, object], t: dict[str, np.ndarray], name: str,
                n: int) -> np.ndarray:
    """formats/codecs.md §2's decode column, in numpy."""
    side = f"__fedrc_codec__/{name}/"
    if codec in ("none", "f16", "bf16"):
        return t[name].astype(np.float32)
    if codec == "int8":
        block = int(params["block"])  # type: ignore[call-overload]
        s = t[side + "scales"]
        assert len(s) == math.ceil(n / block)
        return np.array([t[name][i] * s[i // block] for i in range(n)], dtype=np.float32)
    assert codec == "topk"
    k = float(params["k"])  # type: ignore[arg-type]
    m = 0 if n == 0 else min(n, max(1, math.ceil(k * n)))
    idx = t[side + "indices"]
    assert len(idx) == m
    v = t[name].astype(np.float32)
    if params["values"] == "int8":
        v = v * t[side + "scale"][0]
    d = np.zeros(n, dtype=np.float32)
    d[idx] = v
    return d


CASES = ["none", "f16", "bf16", "int8:block=7", "int8", "topk:k=0.1",
         "topk:k=0.3,values=int8", "topk:k=1"]


@pytest.mark.parametrize("text", CASES)
@pytest.mark.parametrize("n", [0, 1, 6, 7, 8, 21, 300])
def test_decoded_from_the_spec_alone_equals_the_tools_decode(tmp_path: Path, text: str,
                                                           n: int) -> None:
    """Sizes 0, 1 and block-1, block, block+1 (block 7) and several blocks."""
    torch.manual_seed(n)
    delta = torch.randn(n) * 0.01
    c = parse_codec(text)
    enc = c.encode("enc.w", delta)
    path = tmp_path / "c.safetensors"
    save_file(dict(enc.tensors), str(path))
    raw = read_raw(path)
    assert set(raw) == set(enc.tensors)
    ours = c.decode("enc.w", enc.tensors, (n,))
    theirs = spec_decode(c.name, dict(c.values), raw, "enc.w", n)
    np.testing.assert_array_equal(ours.numpy(), theirs)
    assert enc.nbytes == path.stat().st_size - 8 - struct.unpack(
        "<Q", path.read_bytes()[:8])[0]


def test_int8_by_hand() -> None:
    """Blocks of 2: [1, -2 | 0.5] -> scales 2/127 and 0.5/127; q = round(x / s)."""
    c = parse_codec("int8:block=2")
    enc = c.encode("w", torch.tensor([1.0, -2.0, 0.5]))
    s = enc.tensors[side_name("w", "scales")]
    assert s.tolist() == pytest.approx([2 / 127, 0.5 / 127])
    assert enc.tensors["w"].tolist() == [64, -127, 127]  # round(63.5) = 64 (ties to even)
    zeros = c.encode("w", torch.zeros(3))
    assert zeros.tensors[side_name("w", "scales")].tolist() == [1.0, 1.0]


def test_topk_keeps_the_largest_magnitudes_in_index_order() -> None:
    x = torch.tensor([0.1, -5.0, 0.0, 3.0, -0.2, 4.0, 0.3, 0.05, -1.0, 2.0])
    c = parse_codec("topk:k=0.3")  # ceil(3.0) = 3 of 10
    enc = c.encode("w", x)
    assert enc.tensors[side_name("w", "indices")].tolist() == [1, 3, 5]
    assert enc.tensors["w"].tolist() == [-5.0, 3.0, 4.0]
    wide = {**enc.tensors, side_name("w", "indices"): enc.tensors[side_name(
        "w", "indices")].long()}  # another writer's I64 indices: the spec allows both
    assert torch.equal(c.decode("w", wide, (10,)), c.decode("w", enc.tensors, (10,)))
    assert parse_codec("topk:k=0.31").encode("w", x).tensors["w"].numel() == 4
    assert parse_codec("topk:k=0.0001").encode("w", x).tensors["w"].numel() == 1


def test_error_feedback_sends_everything_eventually() -> None:
    """Over T rounds, what was decoded plus the last carry is the sum of the deltas (the
    carry is exactly what each round dropped)."""
    torch.manual_seed(0)
    for text in ("topk:k=0.05", "topk:k=0.05,values=int8", "int8:block=16", "f16"):
        c = parse_codec(text)
        carry, sent, total = None, torch.zeros(200, dtype=torch.float64), \
            torch.zeros(200, dtype=torch.float64)
        for _ in range(30):
            d = torch.randn(200) * 0.01
            enc, carry = c.compress("w", d, carry)
            sent += c.decode("w", enc.tensors, (200,)).double()
            total += d.double()
        assert carry is not None
        np.testing.assert_allclose((sent + carry.double()).numpy(), total.numpy(),
                                   atol=1e-6)
    enc, carry = parse_codec("none").compress("w", torch.ones(3), None)
    assert carry is None


def test_topk_a_larger_than_part_tensor_keeps_its_budget() -> None:
    """A ResNet-50-sized layer (2.36 M values): 1% kept, 6 bytes a kept value."""
    x = torch.randn(2_359_296)
    enc = parse_codec("topk:k=0.01").encode("w", x)
    m = math.ceil(0.01 * x.numel())
    assert enc.tensors["w"].numel() == m and enc.nbytes == m * 6  # I32 index, F16 value
    kept = x.abs()[enc.tensors[side_name("w", "indices")]].min()
    assert int((x.abs() > kept).sum()) < m


def _good(text: str) -> tuple[object, dict[str, torch.Tensor]]:
    c = parse_codec(text)
    return c, dict(c.encode("w", torch.linspace(-1, 1, 20)).tensors)


def _bad(stored: dict[str, torch.Tensor], key: str, value: torch.Tensor | None) -> dict[
        str, torch.Tensor]:
    out = dict(stored)
    if value is None:
        del out[key]
    else:
        out[key] = value
    return out


IDX, SCALES = side_name("w", "indices"), side_name("w", "scales")
FUZZ = [
    ("topk:k=0.2", IDX, lambda t: t.clone().index_fill_(0, torch.tensor([3]), 20),
     "out-of-range", "outside 0..19"),
    ("topk:k=0.2", IDX, lambda t: t.clone().index_fill_(0, torch.tensor([0]), -1),
     "out-of-range", "index -1"),
    ("topk:k=0.2", IDX, lambda t: t.flip(0), "unsorted", "increasing"),
    ("topk:k=0.2", IDX, lambda t: torch.cat([t[:1], t[:-1]]), "repeated", "twice"),
    ("topk:k=0.2", IDX, lambda t: t[:-1], "count", "holds 3 values"),
    ("topk:k=0.2", "w", lambda t: torch.cat([t, t[:1]]), "count", "holds 5 values"),
    ("topk:k=0.2", IDX, lambda t: t.to(torch.int16), "dtype", "is int16"),
    ("topk:k=0.2", "w", lambda t: t.clone().fill_(float("nan")), "non-finite", "not finite"),
    ("topk:k=0.2,values=int8", side_name("w", "scale"), lambda t: t * 0, "scale",
     "not positive"),
    ("topk:k=0.2,values=int8", side_name("w", "scale"), lambda t: t * float("inf"),
     "non-finite", "not finite"),
    ("int8:block=8", SCALES, lambda t: t[:-1], "layout", "holds 2 scales"),
    ("int8:block=8", SCALES, lambda t: torch.cat([t, t]), "layout", "need 3"),
    ("int8:block=8", SCALES, lambda t: -t, "scale", "not positive"),
    ("int8:block=8", SCALES, lambda t: t.clone().fill_(float("nan")), "non-finite",
     "not finite"),
    ("int8:block=8", "w", lambda t: t.reshape(4, 5), "layout", "one dimension"),
    ("int8:block=8", "w", lambda t: t.float(), "dtype", "is float32"),
    ("int8:block=8", SCALES, lambda t: None, "missing", "not in the file"),
    ("f16", "w", lambda t: t.clone().fill_(float("inf")), "non-finite", "not finite"),
    ("bf16", "w", lambda t: t.half(), "dtype", "is float16"),
]


@pytest.mark.parametrize(("text", "key", "change", "kind", "words"), FUZZ)
def test_a_malformed_stored_form_is_refused_naming_the_tensor(
        text: str, key: str, change: object, kind: str, words: str) -> None:
    c, stored = _good(text)
    bad = _bad(stored, key, change(stored[key]))  # type: ignore[operator]
    with pytest.raises(CodecError) as e:
        c.decode("w", bad, (20,))  # type: ignore[attr-defined]
    assert e.value.kind == kind and e.value.field == key
    assert str(e.value).startswith(f"{key}: ") and words in str(e.value)
    assert isinstance(e.value, FedrcError) and e.value.exit_code == 3


@pytest.mark.parametrize(("text", "words"), [
    ("gzip", "unknown codec 'gzip' (known: none, f16, bf16, int8, topk)"),
    ("int8:bits=4", "codec int8 has no parameter 'bits'"),
    ("int8:block=0", "block = 0.0 is outside [1, 1.67772e+07]"),
    ("int8:block=2.5", "block must be an integer"),
    ("topk:k=0", "k = 0.0 is outside (0, 1]"),
    ("topk:k=1.5", "outside (0, 1]"),
    ("topk:values=f32", "values must be one of f16, int8"),
    ("topk:k", "'k' is not PARAM=VALUE"),
])
def test_an_unknown_codec_or_parameter_is_wrong_use(text: str, words: str) -> None:
    with pytest.raises(UsageError) as e:
        parse_codec(text)
    assert words in str(e.value)


def test_f16_refuses_a_delta_beyond_its_range() -> None:
    with pytest.raises(FedrcError, match="does not fit f16.*choose bf16"):
        parse_codec("f16").encode("w", torch.tensor([1e5]))
    assert parse_codec("bf16").encode("w", torch.tensor([1e5])).tensors["w"].isfinite().all()


def test_every_codec_records_its_parameters() -> None:
    assert list(CODECS) == ["none", "f16", "bf16", "int8", "topk"]
    assert parse_codec("int8").record() == {"name": "int8", "params": {"block": 256.0}}
    assert parse_codec("topk:k=0.05").record() == {
        "name": "topk", "params": {"k": 0.05, "values": "f16"}}
