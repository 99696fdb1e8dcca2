"""The least a merge of compressed edges does, as a bare loop: `bench_merge.py`'s floor for
its ``int8`` and ``topk`` modes (issue 46), measured in the same run as the merge and the
read+hash of the inputs it is held against.

What any merge of 8 compressed edges against their base must do, whatever its code: read
and sha256 every input (here on the second core, each file whole, as the baseline does:
the baseline's own work, overlapped with all the rest), decode each edge's stored values
(formats/codecs.md) into the base's, take their weighted mean, write the whole float32
result and sha256 it. Nothing else: no checks, no header, no norms, no screen, every file
mapped and read in place (zero copies). The means are ``add``'s float64 sums for ``int8``
(each edge's decoded float32 value widened, times its weight, added) and, for ``topk``,
the base plus every edge's kept values with its weight in one float32 scatter (its work's
lower bound, not the merge's values). The files are read by hand from the safetensors
layout and the codec's stored names, not through the tool's readers, so that the floor
owes nothing to the code it bounds.

``output_hash="after"``: the output hashed once it is written, as the global's format has
it (its header, which sha256 starts with, holds every input's digest and the screening
record, which the pass makes). ``"during"``: each piece hashed as it is written, beside the
inputs' hashing on the other core, as a format whose header were final before the pass
would allow.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch
from common import read_and_hash

PIECE = 1 << 18  # elements, as the merge's pieces
SIDE = "__fedrc_codec__/"  # the codec's side tensors' prefix (formats/codecs.md)
DTYPES = {"F32": torch.float32, "F16": torch.float16, "I8": torch.int8, "I32": torch.int32,
          "I64": torch.int64}


class _File:
    """A safetensors file mapped whole: its tensor records and each one's bytes."""

    def __init__(self, path: Path) -> None:
        with open(path, "rb") as fh:
            size = struct.unpack("<Q", fh.read(8))[0]
            self.head = json.loads(fh.read(size))
            meta = self.head.pop("__metadata__", None) or {}
            record = json.loads(meta.get("fedrc", "{}")).get("codec") or {}
            self.params = record.get("params", {})  # the codec's parameters (its header)
            self.map = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_COPY)  # private: never written
        self.start = 8 + size

    def tensor(self, name: str, lo: int = 0, hi: int | None = None) -> torch.Tensor:
        """Elements [lo, hi) of tensor ``name``, in place."""
        rec = self.head[name]
        dtype = DTYPES[rec["dtype"]]
        a, b = rec["data_offsets"]
        hi = (b - a) // dtype.itemsize if hi is None else hi
        if hi <= lo:
            return torch.empty(0, dtype=dtype)
        return torch.frombuffer(self.map, dtype=dtype, offset=self.start + a + lo * dtype.itemsize,
                                count=hi - lo)

    def encoded(self, name: str) -> bool:
        """Whether tensor ``name`` is stored by a codec (it has side tensors)."""
        return f"{SIDE}{name}/indices" in self.head or f"{SIDE}{name}/scales" in self.head


def bare_merge(codec: str, edges: list[Path], base: Path, out: Path, output_hash: str
               ) -> float:
    """Seconds the bare loop takes to merge ``edges`` (stored by ``codec``: ``int8`` or
    ``topk``) against ``base`` into ``out`` (made anew)."""
    t = time.perf_counter()
    out.unlink(missing_ok=True)
    inputs = threading.Thread(target=read_and_hash, args=([*edges, base],))
    inputs.start()
    files, b = [_File(p) for p in edges], _File(base)
    weights = [1.0 / len(edges)] * len(edges)
    piece: Callable[[str, int, int, torch.Tensor], torch.Tensor] = \
        _int8(files, weights) if codec == "int8" else _topk(files, weights)
    digest = hashlib.sha256()
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    try:
        for name, rec in sorted(b.head.items(), key=lambda kv: kv[1]["data_offsets"][0]):
            n = (rec["data_offsets"][1] - rec["data_offsets"][0]) // DTYPES[rec["dtype"]].itemsize
            for lo in range(0, n, PIECE):
                hi = min(n, lo + PIECE)
                start = b.tensor(name, lo, hi)
                if rec["dtype"] != "F32":
                    new = start
                elif files[0].encoded(name):
                    new = piece(name, lo, hi, start)
                else:  # stored whole in every edge (BatchNorm's): the edges' mean
                    new = torch.stack([f.tensor(name, lo, hi) for f in files]).mean(dim=0)
                data = new.numpy().data
                os.write(fd, data)
                if output_hash == "during":
                    digest.update(data)
    finally:
        os.close(fd)
        inputs.join()
    if output_hash == "after":
        read_and_hash([out])
    return time.perf_counter() - t


def _int8(files: list[_File], weights: list[float]
          ) -> Callable[[str, int, int, torch.Tensor], torch.Tensor]:
    """A piece's weighted mean of int8 edges: each one's q times its block's scale plus
    the base, widened, times its weight, added (float64), then float32."""
    block = int(files[0].params.get("block", 256))
    wide, acc = torch.empty(PIECE, dtype=torch.float64), torch.empty(PIECE, dtype=torch.float64)
    value = torch.empty(PIECE)

    def piece(name: str, lo: int, hi: int, start: torch.Tensor) -> torch.Tensor:
        n = hi - lo
        for i, (f, w) in enumerate(zip(files, weights, strict=True)):
            q = f.tensor(name, lo, hi)
            scales = f.tensor(f"{SIDE}{name}/scales", lo // block, -(-hi // block))
            v = value[:n].view(-1)
            at = lo % block  # where the piece starts in its first block
            if at == 0 and n % block == 0:
                torch.mul(q.view(-1, block), scales.view(-1, 1), out=v.view(-1, block))
            else:
                torch.mul(q, scales.repeat_interleave(block)[at:at + n], out=v)
            v.add_(start)
            if i == 0:
                acc[:n].copy_(v).mul_(w)
            else:
                acc[:n].add_(wide[:n].copy_(v), alpha=w)
        return acc[:n].float()

    return piece


def _topk(files: list[_File], weights: list[float]
          ) -> Callable[[str, int, int, torch.Tensor], torch.Tensor]:
    """A piece of top-k edges: the base plus zero, every edge's kept values there added
    with its weight in one scatter."""
    rows: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    def piece(name: str, lo: int, hi: int, start: torch.Tensor) -> torch.Tensor:
        if name not in rows:  # a tensor's kept values, read whole, a row an edge
            rows[name] = (torch.stack([f.tensor(f"{SIDE}{name}/indices").long() for f in files]),
                          torch.stack([_kept_values(f, name) * w
                                       for f, w in zip(files, weights, strict=True)]))
        idx, v = rows[name]
        runs = torch.searchsorted(idx, torch.tensor([[lo, hi]]).expand(len(idx), 2)
                                  .contiguous()).tolist()
        at = torch.cat([i[x:y] for i, (x, y) in zip(idx, runs, strict=True)]).sub_(lo)
        vals = torch.cat([r[x:y] for r, (x, y) in zip(v, runs, strict=True)])
        return torch.add(start, 0.0).index_put_((at,), vals, accumulate=True)

    return piece


def _kept_values(f: _File, name: str) -> torch.Tensor:
    """A top-k tensor's kept values as float32 (int8 ones times their scale)."""
    v = f.tensor(name).float()
    scale = f"{SIDE}{name}/scale"
    return v * f.tensor(scale)[0] if scale in f.head else v
