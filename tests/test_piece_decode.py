"""Compressed contributions decoded a piece at a time, as the merge reads them (issue 46,
formats/codecs.md §2): one contribution's decoder and several contributions' decoders
together (the merge's rows), at block and piece boundaries (0, 1, size - 1, size, size + 1)
and odd offsets, from real files, against the spec's decode in numpy; a bad stored value
among several contributions is refused naming the contribution's file, as alone."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from fedrc_edge.codecs import CodecError, parse_codec
from fedrc_edge.formats.compressed import DecodedFile, encode_update, rows_decoder
from fedrc_edge.formats.safetensors_io import SafetensorsFile, write_file
from fedrc_edge.strategies.base import Child, WeightedMean
from fedrc_edge.strategies.workspace import Workspace

from .test_codecs import read_raw, spec_decode


def _bounds(n: int, block: int) -> list[int]:
    """Range ends that fall at, just before and just after a block's and the tensor's
    boundaries."""
    marks = {0, 1, n - 1, n, n + 1, block - 1, block, block + 1, 2 * block + 1, n // 2}
    return sorted(x for x in marks if 0 <= x <= n)


def _contributions(tmp_path: Path, codec: str, sizes: list[int], rows: int
                   ) -> tuple[Path, list[Path], dict[str, torch.Tensor]]:
    """A base of one tensor a size and ``rows`` contributions against it stored by
    ``codec``, as files."""
    gen = torch.Generator().manual_seed(1)
    base = {f"l{i}.weight": torch.randn(n, generator=gen) for i, n in enumerate(sizes)}
    base["l0.weight"][:1] = -0.0  # a negative zero, which value = base + 0.0 makes +0.0
    write_file(tmp_path / "base.safetensors", base, {}, force=True)
    paths = []
    for r in range(rows):
        value = {k: v + 0.05 * torch.randn(v.shape, generator=gen) for k, v in base.items()}
        stored, _ = encode_update(parse_codec(codec), value, base, {})
        p = tmp_path / f"edge-{r}.safetensors"
        write_file(p, stored, {}, force=True)
        paths.append(p)
    return tmp_path / "base.safetensors", paths, base


def _spec_delta(path: Path, codec: str, name: str, n: int) -> np.ndarray:
    c = parse_codec(codec)
    return spec_decode(c.name, c.record_params(), read_raw(path), name, n)


@pytest.mark.parametrize(("codec", "block"), [("int8:block=1", 1), ("int8:block=7", 7),
                                              ("int8", 256), ("topk:k=0.3", 8),
                                              ("topk:k=0.05,values=int8", 8), ("f16", 8)])
def test_one_and_several_contributions_in_pieces_equal_the_spec(tmp_path: Path, codec: str,
                                                                 block: int) -> None:
    sizes = [0, 1, block - 1 or 2, block, block + 1, 3 * block + 2, 1000]
    base_path, paths, base = _contributions(tmp_path, codec, sizes, 3)
    c = parse_codec(codec)
    files = [SafetensorsFile(p) for p in paths]
    with SafetensorsFile(base_path) as b:
        views = [DecodedFile(f, c, b, str(p)) for f, p in zip(files, paths, strict=True)]
        for name, n in zip(base, sizes, strict=True):
            start = base[name].numpy()
            deltas = [_spec_delta(p, codec, name, n) for p in paths]
            values = [(start + d).astype(np.float32) for d in deltas]
            rows = rows_decoder(views, name, Workspace())
            for lo in _bounds(n, block):
                for hi in _bounds(n, block):
                    if hi < lo:
                        continue
                    s = torch.from_numpy(start[lo:hi].copy())
                    together = rows.values_into(lo, hi, s, torch.empty(3, hi - lo))
                    for i in range(3):
                        want = values[i][lo:hi]
                        assert np.array_equal(together[i].numpy(), want), (name, lo, hi, i)
                        out = torch.empty(hi - lo)
                        sq = rows.row(i).value_and_norm_into(lo, hi, s, out)
                        assert np.array_equal(out.numpy(), want), (name, lo, hi, i)
                        # the screen's measure: the decoded update's squared norm
                        exact = float(np.sum(deltas[i][lo:hi].astype(np.float64) ** 2))
                        assert math.isclose(sq, exact, rel_tol=1e-5, abs_tol=1e-12)
                        alone = views[i].piece(name, lo, hi, s)
                        assert np.array_equal(alone.numpy(), want), (name, lo, hi, i)
            # the +0.0 of a negative zero plus nothing, as the dense sum has it
            if name == "l0.weight" and n:
                assert math.copysign(1.0, float(together[0][0])) == math.copysign(
                    1.0, float(values[0][0]))
    for f in files:
        f.close()


def _rewritten(src: Path, dst: Path, key: str, change: object) -> Path:
    raw = {k: torch.from_numpy(v.copy()) for k, v in read_raw(src).items()}
    raw[key] = change(raw[key])  # type: ignore[operator]
    write_file(dst, raw, {}, force=True)
    return dst


@pytest.mark.parametrize(("codec", "side", "change", "kind"), [
    ("int8:block=7", "scales", lambda t: t.index_fill(0, torch.tensor([2]), -1.0), "scale"),
    ("int8:block=7", "scales", lambda t: t.index_fill(0, torch.tensor([0]), math.nan),
     "non-finite"),
    ("topk:k=0.3", "indices", lambda t: t.flip(0).contiguous(), "unsorted"),
    ("topk:k=0.05,values=int8", "scale", lambda t: t * 0, "scale"),
])
def test_a_bad_stored_value_among_several_is_refused_naming_its_file(
        tmp_path: Path, codec: str, side: str, change: object, kind: str) -> None:
    base_path, paths, _ = _contributions(tmp_path, codec, [50], 3)
    key = f"__fedrc_codec__/l0.weight/{side}"
    paths[1] = _rewritten(paths[1], tmp_path / "bad.safetensors", key, change)
    c = parse_codec(codec)
    files = [SafetensorsFile(p) for p in paths]
    with SafetensorsFile(base_path) as b:
        views = [DecodedFile(f, c, b, str(p)) for f, p in zip(files, paths, strict=True)]
        with pytest.raises(CodecError) as err:
            rows_decoder(views, "l0.weight", Workspace())
    assert err.value.kind == kind and err.value.field == key
    assert str(err.value).startswith(f"{tmp_path / 'bad.safetensors'}: {key}: ")
    for f in files:
        f.close()


def _dense_mean(values: list[np.ndarray], weights: list[float]) -> torch.Tensor:
    """The weighted mean as the merge of whole checkpoints sums it: each contribution's
    dense value added in turn (``WeightedMean.add``), rounded to float32."""
    mean = WeightedMean()
    for v, w in zip(values, weights, strict=True):
        mean.add(torch.from_numpy(v), Child(w))
    return mean.mean().float()


@pytest.mark.parametrize(("codec", "rows"), [("topk:k=0.3", 1), ("topk:k=0.05", 5),
                                             ("topk:k=0.05,values=int8", 5),
                                             ("topk:k=0.3", 5)])
def test_the_mean_of_changes_alone_is_the_dense_mean_bit_for_bit(
        tmp_path: Path, codec: str, rows: int) -> None:
    """Top-k contributions' mean from their kept values alone (``changed``,
    ``WeightedMean.add_changed``), which copies the base where no contribution keeps a
    value, equals the sums of their dense spec-decoded values bit for bit (signs of zero
    included), in every piece, with positions kept by several contributions (k = 0.05 of 5
    keeps about 2% of the positions twice), a weight of zero, and bases holding -0.0,
    subnormals and values near the float32 limit; weights that do not sum to one are left
    to the dense sums, and so are rows keeping over a third of a piece between them (k =
    0.3 of 5)."""
    sizes = [1, 7, 1000, 4099]
    base_path, paths, base = _contributions(tmp_path, codec, sizes, rows)
    gen = np.random.default_rng(3)
    raw = gen.dirichlet(np.ones(rows)).tolist()
    weights = [0.0, *raw[1:]] if rows > 1 else [1.0]
    total = math.fsum(weights)
    weights = [w / total for w in weights]
    c = parse_codec(codec)
    files = [SafetensorsFile(p) for p in paths]
    checked = dense = 0
    with SafetensorsFile(base_path) as b:
        views = [DecodedFile(f, c, b, str(p)) for f, p in zip(files, paths, strict=True)]
        for name, n in zip(base, sizes, strict=True):
            start = base[name].numpy().copy()
            if n > 10:
                start[2:6] = [-0.0, 1e-45, -3e38, 3.3e38]  # the base is any float32
            values = [(start + _spec_delta(p, codec, name, n)).astype(np.float32)
                      for p in paths]
            kept = np.zeros(n, dtype=bool)  # the positions some file stores, from its bytes
            for p in paths:
                kept[read_raw(p)[f"__fedrc_codec__/{name}/indices"]] = True
            rows_of = rows_decoder(views, name, Workspace())
            for lo, hi in [(0, n), (0, n // 2), (n // 2, n), (1, n - 1), (3, 4)]:
                if not 0 <= lo <= hi <= n:
                    continue
                s = torch.from_numpy(start[lo:hi].copy())
                changed = rows_of.changed(lo, hi, s)
                if changed is None:  # over a third of the piece kept: the dense sums
                    dense += 1
                    continue
                mean = WeightedMean()
                common = torch.add(s, 0.0)
                assert mean.add_changed(common, changed.at, changed.values, changed.column,
                                        weights)
                got = mean.mean()
                want = _dense_mean([v[lo:hi] for v in values], weights)
                assert torch.equal(got.view(torch.int32), want.view(torch.int32)), \
                    (name, lo, hi)
                # by hand: where no file stores a value, the mean is the base plus zero
                alone = ~kept[lo:hi]
                assert np.array_equal(got.numpy()[alone].view(np.int32),
                                      (start[lo:hi][alone] + np.float32(0)).view(np.int32))
                # numpy's float64 sum of the products, within one float32 spacing
                exact = sum(w * v[lo:hi].astype(np.float64) for w, v in zip(
                    weights, values, strict=True))
                assert np.all(np.abs(got.numpy() - exact) <= np.spacing(
                    np.abs(exact).astype(np.float32))), (name, lo, hi)
                checked += 1
                off = WeightedMean()
                assert not off.add_changed(torch.add(s, 0.0), changed.at, changed.values,
                                           changed.column, [0.9 * w for w in weights])
                assert off.avg is None
    if codec == "topk:k=0.3" and rows == 5:
        assert dense >= 12
    else:
        assert checked >= 12
    for f in files:
        f.close()


def test_indices_stored_int64_beside_int32_ones_decode_together(tmp_path: Path) -> None:
    """formats/codecs.md lets a contribution store a small tensor's indices as int64: read
    beside int32 ones (widened), the rows are each its own spec decode."""
    codec, n = "topk:k=0.3", 50
    base_path, paths, base = _contributions(tmp_path, codec, [n], 3)
    key = "__fedrc_codec__/l0.weight/indices"
    assert read_raw(paths[1])[key].dtype == np.int32
    paths[1] = _rewritten(paths[1], tmp_path / "wide.safetensors", key, lambda t: t.long())
    c = parse_codec(codec)
    files = [SafetensorsFile(p) for p in paths]
    with SafetensorsFile(base_path) as b:
        views = [DecodedFile(f, c, b, str(p)) for f, p in zip(files, paths, strict=True)]
        rows = rows_decoder(views, "l0.weight", Workspace())
        start = base["l0.weight"]
        got = rows.values_into(0, n, start, torch.empty(3, n))
        for i, p in enumerate(paths):
            want = (start.numpy() + _spec_delta(p, codec, "l0.weight", n)).astype(np.float32)
            assert np.array_equal(got[i].numpy(), want), i
    for f in files:
        f.close()
