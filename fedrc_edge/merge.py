"""`fedrc merge`: the cloud aggregation of edge checkpoints into the next global checkpoint.

Tensors are streamed one name at a time across all edges (memory about one checkpoint plus
one tensor per edge); each edge's sha256 is computed from the same reads, in file order.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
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
from .safetensors_io import StreamWriter, bytes_to_tensor
from .stats import Gaussian
from .strategies import Strategy, is_buffer, scaffold_control, server_update
from .weights import child_weights

NEEDS_BASE = ("fedavgm", "fednova", "feddyn", "scaffold")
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
        return _merge(edges, base, strategy, out, force)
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
    try:
        scaffold_total = sum(len(e.header["children"]) for e in edges)
        for info in order:
            tensors = []
            for e, hs, ok in zip(edges, hashers, inline, strict=True):
                raw_info = e.file.by_name[info.name]
                raw = e.file.read_bytes(raw_info)
                if ok:
                    hs.update(raw)
                tensor = bytes_to_tensor(raw, raw_info)
                if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                    raise FedrcError(f"{e.path}: tensor {info.name!r} has non-finite values")
                tensors.append(tensor)
            if not info.name.startswith(STATE_PREFIX):
                start = base.read(info.name) if base is not None else None
                state = {}
                for key in node_keys:
                    sname = f"{STATE_PREFIX}{key}.{info.name}"
                    if base is not None and sname in base.file.by_name:
                        state[key] = base.read(sname)
                new, new_state = server_update(
                    strategy, info.name, tensors, weights, start, steps, state
                )
                writer.write(new)
                if strategy.name in ("fedavgm", "feddyn") and new_state:
                    writer.write(new_state[node_keys[0]])
            elif strategy.name == "scaffold" and info.name.startswith(f"{STATE_PREFIX}dc."):
                pname = info.name[len(STATE_PREFIX) + 3:]
                assert base is not None
                c_old = base.read(f"{STATE_PREFIX}c.{pname}")
                total = torch.zeros(c_old.shape, dtype=torch.float64)
                for tensor in tensors:
                    total.add_(tensor.to(torch.float64))
                writer.write(scaffold_control(c_old, total, scaffold_total))
        digests = []
        for e, hs, ok in zip(edges, hashers, inline, strict=True):
            digests.append(hs.hexdigest() if ok else sha256_file(e.path))
        for child, record, dg in zip(children, header["provenance"]["inputs"], digests,
                                     strict=False):
            child["sha256"] = dg
            record["sha256"] = dg
        validate_header(header, str(out))
        writer.finish({META_KEY: dumps_header(header)})
    except BaseException:
        writer.abort()
        raise
    return {"path": str(out), "sha256": sha256_file(out), "header": header}

