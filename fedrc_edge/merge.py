"""`fedrc merge`: the cloud aggregation of edge checkpoints into the next global checkpoint.

Tensors are streamed one name at a time across all edges (memory about one checkpoint plus
one tensor per edge); each edge's sha256 is computed from the same reads, in file order.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch

from .atomic import sha256_file
from .checkpoint import (
    FORMAT,
    META_KEY,
    STATE_PREFIX,
    VERSION,
    Checkpoint,
    dumps_header,
    open_checkpoint,
    validate_header,
)
from .errors import FedrcError
from .provenance import file_input, provenance
from .safetensors_io import StreamWriter, TensorInfo, bytes_to_flat
from .stats import Gaussian
from .strategies import Aggregate, Strategy, is_buffer, scaffold_control
from .weights import child_weights

NEEDS_BASE = ("fedavgm", "fednova", "feddyn", "scaffold")
CHUNK = 1 << 18  # elements a piece: the float64 accumulator stays in cache across edges
_PLACEHOLDER = "0" * 64


def _check_edges(edges: list[Checkpoint]) -> None:
    first = edges[0]
    ids: set[str] = set()
    for e in edges:
        h = e.header
        where = str(e.path)
        if h["kind"] != "edge":
            raise FedrcError(f"{where}: is a {h['kind']} checkpoint, merge takes edge checkpoints")
        if h["stats"] is None:
            raise FedrcError(f"{where}: edge checkpoint has no stats")
        if h["id"] in ids:
            raise FedrcError(f"{where}: duplicate edge id {h['id']!r}")
        ids.add(h["id"])
        if h["base"] is None or h["base"] != first.header["base"]:
            raise FedrcError(f"{where}: started from a different base than {first.path}")
        if h["model"] != first.header["model"]:
            raise FedrcError(f"{where}: model {h['model']} differs from {first.path}'s")
        if h["strategy"] != first.header["strategy"]:
            raise FedrcError(f"{where}: strategy differs from {first.path}'s")
        mine = [(t.name, t.dtype, t.shape) for t in e.file.tensors]
        theirs = [(t.name, t.dtype, t.shape) for t in first.file.tensors]
        if sorted(mine) != sorted(theirs):
            diff = sorted(set(mine) ^ set(theirs))[:3]
            raise FedrcError(f"{where}: tensor names, shapes or dtypes differ from "
                             f"{first.path}'s (e.g. {diff[0][0]!r})")


def merge(
    edge_paths: Sequence[str | Path],
    out: str | Path,
    base_path: str | Path | None = None,
    force: bool = False,
) -> dict[str, Any]:
    if not edge_paths:
        raise FedrcError("merge needs at least one edge checkpoint")
    edges: list[Checkpoint] = []
    base: Checkpoint | None = None
    try:
        for p in edge_paths:
            edges.append(open_checkpoint(p))
        edges.sort(key=lambda e: e.header["id"])
        _check_edges(edges)
        head = edges[0].header
        strategy = Strategy.from_json(head["strategy"])
        if base_path is not None:
            base = open_checkpoint(base_path)
            base_sha = sha256_file(base_path)
            if base_sha != head["base"]["sha256"]:
                raise FedrcError(f"{base_path}: is not the base the edges started from")
        elif strategy.name in NEEDS_BASE:
            raise FedrcError(f"strategy {strategy.name} needs --base (the global checkpoint "
                             "the edges started from)")
        # One torch thread: the second core hashes the inputs, and torch's intra-op threads
        # fighting that thread for it made merging twice as slow.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return _merge(edges, base, strategy, out, force)
        finally:
            torch.set_num_threads(threads)
    finally:
        for e in edges:
            e.close()
        if base is not None:
            base.close()


def _merge(
    edges: list[Checkpoint],
    base: Checkpoint | None,
    strategy: Strategy,
    out: str | Path,
    force: bool,
) -> dict[str, Any]:
    head = edges[0].header
    stats = [Gaussian.from_json(e.header["stats"], f"{e.path}: stats") for e in edges]
    cw = child_weights(stats)
    weights = cw.chosen(strategy.weighting)
    steps = [float(e.header.get("steps", 0)) for e in edges]
    order = edges[0].file.tensors  # read every edge in the first one's file order
    node_keys = strategy.spec.node_state
    specs: list[tuple[str, str, tuple[int, ...]]] = []
    for t in order:
        if not t.name.startswith(STATE_PREFIX):
            specs.append((t.name, t.dtype, t.shape))
            if strategy.name in ("fedavgm", "feddyn") and t.dtype in ("F32", "F64", "F16", "BF16") \
                    and not is_buffer(t.name):
                specs.append((f"{STATE_PREFIX}{node_keys[0]}.{t.name}", "F32", t.shape))
        elif strategy.name == "scaffold" and t.name.startswith(f"{STATE_PREFIX}dc."):
            specs.append((f"{STATE_PREFIX}c.{t.name[len(STATE_PREFIX) + 3:]}", "F32", t.shape))
    inline = [
        [(t.start, t.name) for t in e.file.tensors] == [(t.start, t.name) for t in order]
        for e in edges
    ]
    hashers = [hashlib.sha256() for _ in edges]
    for e, hs, ok in zip(edges, hashers, inline, strict=True):
        if ok:
            hs.update(struct.pack("<Q", len(e.file.header_bytes)) + e.file.header_bytes)

    children = [
        {
            "id": e.header["id"], "kind": "edge", "n": g.n, "mean": g.mean, "var": g.var,
            "distance": d, "weight": w, "proportion": pr, "sha256": _PLACEHOLDER,
        }
        for e, g, d, w, pr in zip(edges, stats, cw.distances, weights, cw.proportion, strict=True)
    ]
    base_ref = head["base"]
    header: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "kind": "global",
        "id": "cloud",
        "round": int(base_ref["round"]) + 1,
        "model": head["model"],
        "strategy": head["strategy"],
        "stats": cw.parent.to_json(),
        "children": children,
        "base": base_ref,
        "provenance": provenance(
            {"weighting": strategy.weighting, "edges": len(edges)},
            [file_input("edge", e.path, _PLACEHOLDER) for e in edges]
            + ([file_input("base", base.path, base_ref["sha256"])] if base is not None else []),
            seed=None,
        ),
    }
    writer = StreamWriter(out, specs, {META_KEY: dumps_header(header)}, force=force)
    # sha256 of the inputs runs on a second core while this one aggregates (hashlib releases
    # the GIL); one worker keeps each file's pieces in order.
    hashing = ThreadPoolExecutor(max_workers=1)
    pending: list[Future[None]] = []
    try:
        scaffold_total = sum(len(e.header["children"]) for e in edges)
        for info in order:
            model_tensor = not info.name.startswith(STATE_PREFIX)
            is_dc = strategy.name == "scaffold" and info.name.startswith(f"{STATE_PREFIX}dc.")
            item = info.nbytes // max(_numel(info.shape), 1) if info.nbytes else 1
            count = _numel(info.shape)
            state_parts: list[torch.Tensor] = []
            for a in range(0, max(count, 1), CHUNK):
                b = min(count, a + CHUNK)
                last = b >= count
                parts = []
                for e, hs, ok in zip(edges, hashers, inline, strict=True):
                    raw = e.file.read_bytes(e.file.by_name[info.name], a * item, b * item)
                    if ok:
                        pending.append(hashing.submit(hs.update, raw))
                    parts.append(bytes_to_flat(raw, info.dtype))
                for f in pending[: -2 * len(edges)]:  # bounded: two pieces an edge in flight
                    f.result()
                del pending[: -2 * len(edges)]
                if model_tensor:
                    new, new_state = _aggregate_piece(strategy, info, parts, weights, steps,
                                                      base, node_keys, edges, a * item,
                                                      b * item)
                    writer.write_part(new, last)
                    if new_state is not None:
                        state_parts.append(new_state)
                elif is_dc:
                    total = parts[0].to(torch.float64)
                    for p in parts[1:]:
                        total.add_(p)
                    assert base is not None
                    pname = info.name[len(STATE_PREFIX) + 3:]
                    c_info = base.file.by_name[f"{STATE_PREFIX}c.{pname}"]
                    c_old = bytes_to_flat(base.file.read_bytes(c_info, a * 4, b * 4), "F32")
                    writer.write_part(scaffold_control(c_old, total, scaffold_total), last)
            if state_parts:
                writer.write(torch.cat(state_parts).reshape(info.shape))
        for f in pending:
            f.result()
        digests = []
        for e, hs, ok in zip(edges, hashers, inline, strict=True):
            digests.append(hs.hexdigest() if ok else sha256_file(e.path))
        for child, record, dg in zip(children, header["provenance"]["inputs"], digests,
                                     strict=False):
            child["sha256"] = dg
            record["sha256"] = dg
        validate_header(header, str(out))
        out_sha = writer.finish({META_KEY: dumps_header(header)}, digest=True)
    except BaseException:
        writer.abort()
        raise
    finally:
        hashing.shutdown(wait=True)
    return {"path": str(out), "sha256": out_sha, "header": header}


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


def _aggregate_piece(
    strategy: Strategy, info: TensorInfo, parts: list[torch.Tensor], weights: list[float],
    steps: list[float], base: Checkpoint | None, node_keys: tuple[str, ...],
    edges: list[Checkpoint], lo: int, hi: int,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One piece (bytes [lo, hi)) of one tensor across all edges: its aggregate, and the
    node state piece where the strategy keeps one for this tensor."""
    start = None
    state: dict[str, torch.Tensor] = {}
    if base is not None:
        start = bytes_to_flat(base.file.read_bytes(base.file.by_name[info.name], lo, hi),
                              info.dtype)
        for key in node_keys:
            sinfo = base.file.by_name.get(f"{STATE_PREFIX}{key}.{info.name}")
            if sinfo is not None:  # same elements, in the state's own dtype
                scale = sinfo.nbytes // max(info.nbytes, 1) if info.nbytes else 1
                num = sinfo.nbytes * lo // info.nbytes if info.nbytes else 0
                state[key] = bytes_to_flat(
                    base.file.read_bytes(sinfo, num, num + (hi - lo) * scale), sinfo.dtype)
    agg = Aggregate(strategy)
    for p, w, tau in zip(parts, weights, steps, strict=True):
        agg.add(p, w, tau, start)
    _check_finite(agg, info.name, edges)
    new, new_state = agg.finish(info.name, start, state)
    if strategy.name in ("fedavgm", "feddyn") and new_state:
        return new, new_state[node_keys[0]]
    return new, None


def _check_finite(agg: Aggregate, name: str, edges: list[Checkpoint]) -> None:
    """A NaN or infinity in any child propagates into the float64 sum (even at weight 0), so
    one check of the sum suffices; only then are the children searched for the culprit."""
    if agg.avg is None or not agg.avg.is_floating_point() or math.isfinite(float(agg.avg.sum())):
        return  # the float64 sum of float32 values cannot overflow: a finite sum is exact proof
    for e in edges:
        t = e.read(name)
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise FedrcError(f"{e.path}: tensor {name!r} has non-finite values")
    raise FedrcError(f"tensor {name!r}: the weighted sum overflows")

