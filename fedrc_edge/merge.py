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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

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
from .guards import check_output, check_readable
from .models import check_model_header, tensor_specs
from .provenance import file_input, provenance
from .safetensors_io import StreamWriter, TensorInfo, bytes_to_flat
from .screening import (
    ClaimError,
    Screening,
    cap_weights,
    check_disjoint_logs,
    check_edge_claims,
    check_model_tensors,
    screen_updates,
)
from .signing import (
    SIGNATURE_TENSOR,
    Roster,
    SignatureCheck,
    SigningKey,
    check_signature,
    require_valid,
)
from .stats import Gaussian
from .strategies import Aggregate, Strategy, is_buffer, scaffold_control
from .weights import child_weights

NEEDS_BASE = ("fedavgm", "fednova", "feddyn", "scaffold")
CHUNK = 1 << 18  # elements a piece: the float64 accumulator stays in cache across edges
_PLACEHOLDER = "0" * 64


@dataclass(frozen=True)
class MergeOptions:
    """How the cloud merges: what it trusts, how it screens, whether it signs."""

    base_path: str | Path | None = None
    force: bool = False
    sign_key: SigningKey | None = None
    roster: Roster | None = None
    max_update_ratio: float = 10.0
    drop_outliers: bool = False
    max_weight: float | None = None
    allow_shared_logs: bool = False  # two edges may list the same log (by sha256)


def _check_edges(edges: list[Checkpoint], roster: Roster | None, allow_shared_logs: bool
                 ) -> None:
    """Everything that can be refused from the headers alone, before any tensor is read."""
    first = edges[0]
    ids: set[str] = set()
    theirs = _layout(first)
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
        if roster is not None:
            record = h.get("signer")
            roster.check(where, h["id"], SignatureCheck(record is not None,
                                                        record and record["fingerprint"]))
        if h["base"] is None or h["base"] != first.header["base"]:
            raise FedrcError(f"{where}: started from a different base than {first.path}")
        if h["model"] != first.header["model"]:
            raise FedrcError(f"{where}: model {h['model']} differs from {first.path}'s")
        if h["strategy"] != first.header["strategy"]:
            raise FedrcError(f"{where}: strategy differs from {first.path}'s")
        check_model_header(where, h["model"])
        check_edge_claims(where, h)
        mine = _layout(e)
        check_model_tensors(where, h["model"]["name"],
                            tensor_specs(h["model"]["name"], h["model"]["num_classes"]),
                            {n: (d, s) for n, d, s in mine if not n.startswith(STATE_PREFIX)})
        if sorted(mine) != sorted(theirs):
            diff = sorted(set(mine) ^ set(theirs))[:3]
            raise FedrcError(f"{where}: tensor names, shapes or dtypes differ from "
                             f"{first.path}'s (e.g. {diff[0][0]!r})")
    if not allow_shared_logs:
        check_disjoint_logs([(str(e.path), e.header) for e in edges])


def _layout(e: Checkpoint) -> list[tuple[str, str, tuple[int, ...]]]:
    return [(t.name, t.dtype, t.shape) for t in e.file.tensors if t.name != SIGNATURE_TENSOR]


def merge(
    edge_paths: Sequence[str | Path],
    out: str | Path,
    opts: MergeOptions | None = None,
) -> dict[str, Any]:
    """Merge one round's edge checkpoints into the next global checkpoint.

    Refuses (exit 3) edges that fail the roster, their own claims, the model they name, or
    the update screen; ``opts.drop_outliers`` leaves screened edges out instead. The result
    carries ``warnings`` for what was accepted without proof (unsigned edges, no screen)."""
    opts = opts or MergeOptions()
    if not edge_paths:
        raise FedrcError("merge needs at least one edge checkpoint")
    inputs = [*edge_paths, *([opts.base_path] if opts.base_path is not None else [])]
    check_readable(inputs, "input")
    check_output(out, inputs, opts.force)
    edges: list[Checkpoint] = []
    base: Checkpoint | None = None
    try:
        for p in edge_paths:
            edges.append(open_checkpoint(p))
        edges.sort(key=lambda e: e.header["id"])
        _check_edges(edges, opts.roster, opts.allow_shared_logs)
        head = edges[0].header
        strategy = Strategy.from_json(head["strategy"])
        if opts.base_path is not None:
            base = open_checkpoint(opts.base_path)
            base_sha, base_check = base.hash_and_verify()
            require_valid(str(opts.base_path), base_check)
            if base_sha != head["base"]["sha256"]:
                raise FedrcError(f"{opts.base_path}: is not the base the edges started from")
        elif strategy.name in NEEDS_BASE:
            raise FedrcError(f"strategy {strategy.name} needs --base (the global checkpoint "
                             "the edges started from)")
        # One torch thread: the second core hashes the inputs, and torch's intra-op threads
        # fighting that thread for it made merging twice as slow.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return _merge_screened(edges, base, strategy, out, opts)
        finally:
            torch.set_num_threads(threads)
    finally:
        for e in edges:
            e.close()
        if base is not None:
            base.close()


def _merge_screened(edges: list[Checkpoint], base: Checkpoint | None, strategy: Strategy,
                    out: str | Path, opts: MergeOptions) -> dict[str, Any]:
    """Merge, screening update norms in the same pass; when an edge is screened out, the
    pass is aborted and (with ``drop_outliers``) redone without it."""
    warnings = []
    unsigned = [e.header["id"] for e in edges if "signer" not in e.header]
    if opts.roster is None and unsigned:
        warnings.append(f"accepted {len(unsigned)} unsigned edge(s) without a roster "
                        f"({', '.join(unsigned)}); pass --trusted-keys to require signatures")
    if base is None:
        warnings.append("update screening skipped: it needs --base (the global checkpoint "
                        "the edges started from)")
    res = _merge(edges, base, strategy, out, opts, None)
    screen = res.pop("screening")
    if screen is None or not screen.outliers:
        res["warnings"] = warnings
        return res
    if not opts.drop_outliers:
        worst = max(screen.outliers, key=lambda i: screen.ratios[i])
        path = next(e.path for e in edges if e.header["id"] == worst)
        raise ClaimError(str(path), "update", f"norm {screen.norms[worst]:.6g} is "
                         f"{screen.ratios[worst]:.3g}x the median of the other edges' (limit "
                         f"{screen.ratio_limit:g}, --max-update-ratio); pass --drop-outliers "
                         "to leave it out")
    kept = [e for e in edges if e.header["id"] not in screen.outliers]
    if not kept:
        raise FedrcError("every edge was screened out")
    warnings.append(f"left out screened edge(s): {', '.join(screen.outliers)}")
    res = _merge(kept, base, strategy, out, opts, screen)
    res.pop("screening")
    res["warnings"] = warnings
    return res


def _merge(
    edges: list[Checkpoint],
    base: Checkpoint | None,
    strategy: Strategy,
    out: str | Path,
    opts: MergeOptions,
    screened: Screening | None,
) -> dict[str, Any]:
    head = edges[0].header
    stats = [Gaussian.from_json(e.header["stats"], f"{e.path}: stats") for e in edges]
    cw = child_weights(stats)
    chosen = cw.chosen(strategy.weighting)
    weights = chosen if opts.max_weight is None else cap_weights(chosen, opts.max_weight)
    steps = [float(e.header.get("steps", 0)) for e in edges]
    order = [t for t in edges[0].file.tensors if t.name != SIGNATURE_TENSOR]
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
    inline = [_same_layout(e, order) for e in edges]
    hashers = [hashlib.sha256() for _ in edges]
    for e, hs, ok in zip(edges, hashers, inline, strict=True):
        if ok:
            hs.update(struct.pack("<Q", len(e.file.header_bytes)) + e.file.header_bytes)

    children = [
        {
            "id": e.header["id"], "kind": "edge", "n": g.n, "mean": g.mean, "var": g.var,
            "distance": d, "weight": w, "proportion": pr, "sha256": _PLACEHOLDER,
            **({"uncapped_weight": u} if opts.max_weight is not None else {}),
        }
        for e, g, d, w, pr, u in zip(edges, stats, cw.distances, weights, cw.proportion, chosen,
                                     strict=True)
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
            {"weighting": strategy.weighting, "edges": len(edges),
             "max_update_ratio": opts.max_update_ratio, "drop_outliers": opts.drop_outliers,
             "max_weight": opts.max_weight},
            [file_input("edge", e.path, _PLACEHOLDER) for e in edges]
            + ([file_input("base", base.path, base_ref["sha256"])] if base is not None else []),
            seed=None,
        ),
    }
    if opts.sign_key is not None:
        header["signer"] = opts.sign_key.signer_record()
    norms = [0.0] * len(edges)
    prefixes: dict[int, Any] = {}
    hashing = ThreadPoolExecutor(max_workers=1)
    pending: list[Future[None]] = []
    writer = None
    try:
        writer = StreamWriter(out, specs, {META_KEY: dumps_header(header)}, force=opts.force,
                              signer=opts.sign_key, reserve=_SCREEN_ROOM * (len(edges) + 2))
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
                    _check_buffer_piece(info.name, parts, edges)
                    new, new_state = _aggregate_piece(strategy, info, parts, weights, steps,
                                                      base, node_keys, edges, a * item,
                                                      b * item, norms)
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
        for i, (e, hs, ok) in enumerate(zip(edges, hashers, inline, strict=True)):
            sig = e.signature()
            if ok and sig is not None:
                pending.append(hashing.submit(_snapshot_then_update, prefixes, i, hs, sig))
        for f in pending:
            f.result()
        digests = []
        for i, (e, hs, ok) in enumerate(zip(edges, hashers, inline, strict=True)):
            if ok:
                sig = e.signature()
                prefix = prefixes[i] if sig is not None else hs
                check = check_signature(e.header, sig, prefix.digest())
                sha = hs.hexdigest()
            else:
                sha, check = e.hash_and_verify()
            require_valid(str(e.path), check)
            digests.append(sha)
        for child, record, dg in zip(children, header["provenance"]["inputs"], digests,
                                     strict=False):
            child["sha256"] = dg
            record["sha256"] = dg
        screen = None
        if base is not None:
            ids = [e.header["id"] for e in edges]
            screen = screen_updates(dict(zip(ids, (math.sqrt(n) for n in norms), strict=True)),
                                    opts.max_update_ratio)
            if screen.outliers and screened is None:
                writer.abort()
                return {"screening": screen}
            header["screening"] = _screening_record(screened or screen, opts, weights, chosen)
        validate_header(header, str(out))
        out_sha = writer.finish({META_KEY: dumps_header(header)}, digest=True)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        hashing.shutdown(wait=True)
    return {"path": str(out), "sha256": out_sha, "header": header, "screening": screen}


_SCREEN_ROOM = 192  # header bytes reserved per edge for the screening record


def _screening_record(screen: Screening, opts: MergeOptions, weights: list[float],
                      chosen: list[float]) -> dict[str, Any]:
    rec = screen.to_json()
    rec["dropped"] = list(screen.outliers)
    rec["max_weight"] = opts.max_weight
    rec["capped"] = weights != chosen
    return rec


def _snapshot_then_update(prefixes: dict[int, Any], i: int, hs: Any, sig: bytes) -> None:
    """On the hashing thread, in order: the digest state before the signature, then it."""
    prefixes[i] = hs.copy()
    hs.update(sig)


def _same_layout(e: Checkpoint, order: list[TensorInfo]) -> bool:
    """Its tensors sit at the same offsets as the first edge's, so one in-order read of the
    tensors hashes the whole file (the signature, if any, last)."""
    mine = [(t.start, t.name) for t in e.file.tensors if t.name != SIGNATURE_TENSOR]
    return mine == [(t.start, t.name) for t in order] and (
        SIGNATURE_TENSOR not in e.file.by_name or e.signature() is not None)


def _check_buffer_piece(name: str, parts: list[torch.Tensor], edges: list[Checkpoint]) -> None:
    """BatchNorm running variances are averages of squares: a negative one is forged."""
    if not name.endswith("running_var"):
        return
    for e, p in zip(edges, parts, strict=True):
        if p.numel() and float(p.min()) < 0:
            raise ClaimError(str(e.path), f"tensor {name!r}", "has a negative running variance")


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


def _aggregate_piece(
    strategy: Strategy, info: TensorInfo, parts: list[torch.Tensor], weights: list[float],
    steps: list[float], base: Checkpoint | None, node_keys: tuple[str, ...],
    edges: list[Checkpoint], lo: int, hi: int, norms: list[float],
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One piece (bytes [lo, hi)) of one tensor across all edges: its aggregate, and the
    node state piece where the strategy keeps one for this tensor. Adds each edge's squared
    update (parameters only) to ``norms``."""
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
    if start is not None and start.is_floating_point() and not is_buffer(info.name):
        # in the stored dtype: a screen against a 10x limit needs no float64 sums, and the
        # widening copy doubled the cost of merging (never in place: p's bytes are hashed)
        for i, p in enumerate(parts):
            d = p - start
            norms[i] += float(torch.dot(d, d)) if d.dtype in (torch.float32, torch.float64) \
                else float(torch.dot(d.float(), d.float()))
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

