"""The merge benchmark's bare loop (benchmarks/bare_merge.py) does the whole work of a
merge of compressed edges: its output is the edges' weighted mean as formats/codecs.md's
decode gives them, written here in numpy from the files' bytes. A floor that did less than
a merge must would prove nothing about the merge. Sizes at the loop's piece (2^18
elements): one under, at, one over, several pieces; blocks that straddle pieces."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from fedrc_edge.codecs import parse_codec
from fedrc_edge.formats.compressed import encode_update

from .test_codecs import read_raw

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bare_merge import PIECE, bare_merge  # noqa: E402

SIZES = {"a.weight": 1, "b.weight": PIECE - 1, "c.weight": PIECE, "d.weight": PIECE + 1,
         "e.weight": 2 * PIECE + 5}


def _files(root: Path, text: str, edges: int) -> tuple[list[Path], Path]:
    """A base (parameters of the sizes above, a BatchNorm buffer, a counter) and ``edges``
    contributions stored by codec ``text``, as the tool encodes them."""
    gen = torch.Generator().manual_seed(1)
    base = {k: torch.randn(n, generator=gen) for k, n in SIZES.items()}
    base["bn.running_mean"] = torch.randn(64, generator=gen)
    base["bn.num_batches_tracked"] = torch.tensor(7, dtype=torch.int64)
    save_file(base, root / "base.safetensors")
    c = parse_codec(text)
    paths = []
    for i in range(edges):
        values = {k: v + 0.01 * torch.randn(v.shape, generator=gen) if v.is_floating_point()
                  else v for k, v in base.items()}
        stored, _ = encode_update(c, values, base, {})
        p = root / f"edge-{i}.safetensors"
        save_file(stored, p, metadata={"fedrc": json.dumps({"codec": c.record()})})
        paths.append(p)
    return paths, root / "base.safetensors"


def _spec_value(t: dict[str, np.ndarray], base: np.ndarray, name: str, text: str
                ) -> np.ndarray:
    """An edge's value of ``name``: the base plus formats/codecs.md's decode (int8: q times
    its block's scale; top-k: zeros but at the indices, the values)."""
    side = f"__fedrc_codec__/{name}/"
    if text.startswith("int8"):
        block = int(text.split("=")[1]) if "=" in text else 256
        d = t[name].astype(np.float32) * np.repeat(t[side + "scales"], block)[:len(base)]
    else:
        d = np.zeros(len(base), dtype=np.float32)
        v = t[name].astype(np.float32)
        d[t[side + "indices"]] = v * t[side + "scale"][0] if side + "scale" in t else v
    return base + d.astype(np.float32)


@pytest.mark.parametrize("text", ["int8", "int8:block=7", "topk:k=0.01", "topk:k=0.3",
                                  "topk:k=0.05,values=int8"])
@pytest.mark.parametrize("output_hash", ["after", "during"])
def test_the_bare_loop_writes_the_edges_mean(tmp_path: Path, text: str, output_hash: str
                                             ) -> None:
    edges, base = _files(tmp_path, text, 3)
    out = tmp_path / "out.bin"
    bare_merge(text.split(":")[0], edges, base, out, output_hash)
    b = read_raw(base)
    rows = [read_raw(p) for p in edges]
    blob = base.read_bytes()
    head = json.loads(blob[8:8 + int.from_bytes(blob[:8], "little")])
    order = sorted((k for k in head if k != "__metadata__"),
                   key=lambda k: head[k]["data_offsets"][0])
    got, at = out.read_bytes(), 0
    assert len(got) == sum(head[k]["data_offsets"][1] - head[k]["data_offsets"][0]
                           for k in order)
    for name in order:
        a, z = head[name]["data_offsets"]
        mine = np.frombuffer(got[at:at + z - a], dtype=b[name].dtype).reshape(b[name].shape)
        at += z - a
        if name.endswith("num_batches_tracked"):  # an integer: the base's
            assert mine.tobytes() == b[name].tobytes()
            continue
        values = [r[name] if name.startswith("bn.") else _spec_value(r, b[name], name, text)
                  for r in rows]
        want = np.mean(np.stack(values).astype(np.float64), axis=0)
        spacing = np.spacing(np.float32(max(float(np.abs(want).max()), 1.0)))
        assert float(np.abs(mine - want).max()) <= 4 * spacing, name
    assert at == len(got)
