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
from .option_values import number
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
from .strategies import (
    BufferAggregate,
    Child,
    Strategy,
    WeightedMean,
    is_parameter,
    state_name,
    strategy_from_json,
)
from .tracking import EventLog, log_merge, require_tensorboard, run_folder
from .weights import child_weights

CHUNK = 1 << 18  # elements a piece: the float64 accumulator stays in cache across edges
FLOATS = ("F64", "F32", "F16", "BF16")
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
    tensorboard: Path | None = None  # TensorBoard runs: the cloud's weights by round

    def __post_init__(self) -> None:
        number("--max-update-ratio", self.max_update_ratio, 0.0, low_open=True)
        if self.max_weight is not None:
            number("--max-weight", self.max_weight, 0.0, 1.0, low_open=True)
        if self.tensorboard is not None:
            require_tensorboard()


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
        strategy = strategy_from_json(head["strategy"], f"{edges[0].path}: strategy")
        _check_upward(edges, strategy)
        if opts.base_path is not None:
            base = open_checkpoint(opts.base_path)
            base_sha, base_check = base.hash_and_verify()
            require_valid(str(opts.base_path), base_check)
            if base_sha != head["base"]["sha256"]:
                raise FedrcError(f"{opts.base_path}: is not the base the edges started from "
                                 f"(they started from round {head['base']['round']}, sha256 "
                                 f"{head['base']['sha256']}; this is round "
                                 f"{base.header['round']}, sha256 {base_sha})")
        elif strategy.needs_base():
            raise FedrcError(f"strategy {strategy.name} needs --base (the global checkpoint "
                             "the edges started from)")
        # One torch thread: the second core hashes the inputs, and torch's intra-op threads
        # fighting that thread for it made merging twice as slow.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            res = _merge_screened(edges, base, strategy, out, opts)
        finally:
            torch.set_num_threads(threads)
        if opts.tensorboard is not None:
            with EventLog(run_folder(opts.tensorboard, "cloud")) as events:
                log_merge(events, res["header"])
        return res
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
    if len(edges) == 1:
        warnings.append("one edge: its update is not screened (the screen compares edges "
                        "with each other); merge a round's edges together")
    if base is None and len(edges) > 1:
        warnings.append("no --base: screened each edge's parameter norm |edge| against the "
                        "median of the others' (catches a scaled model, not a poisoned update "
                        "of normal size); pass --base to screen updates |edge - base|")
    res = _merge(edges, base, strategy, out, opts, None)
    screen = res.pop("screening")
    if not screen.outliers:
        res["warnings"] = warnings
        return res
    if not opts.drop_outliers:
        worst = max(screen.outliers, key=lambda i: screen.ratios[i])
        path = next(e.path for e in edges if e.header["id"] == worst)
        what = "update" if screen.measure == "update" else "parameters"
        raise ClaimError(str(path), what, f"norm {screen.norms[worst]:.6g} is "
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
    order = [t for t in edges[0].file.tensors if not t.name.startswith(STATE_PREFIX)]
    cloud_keys = strategy.node_state("cloud")
    specs: list[tuple[str, str, tuple[int, ...]]] = []
    for t in order:
        specs.append((t.name, t.dtype, t.shape))
        if is_parameter(t.name, t.dtype in FLOATS):
            specs += [(state_name(key, t.name), "F32", t.shape) for key in cloud_keys]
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
        **_pooled_labels(edges),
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
        hashed = {i: hashing.submit(e.hash_and_verify)
                  for i, (e, ok) in enumerate(zip(edges, inline, strict=True)) if not ok}
        for info in order:
            param = is_parameter(info.name, info.dtype in FLOATS)
            item = info.nbytes // max(_numel(info.shape), 1) if info.nbytes else 1
            count = _numel(info.shape)
            state_parts: dict[str, list[torch.Tensor]] = {k: [] for k in cloud_keys} \
                if param else {}
            for a in range(0, max(count, 1), CHUNK):
                b = min(count, a + CHUNK)
                parts = []
                for e, hs, ok in zip(edges, hashers, inline, strict=True):
                    raw = e.file.read_bytes(e.file.by_name[info.name], a * item, b * item)
                    if ok:
                        pending.append(hashing.submit(hs.update, raw))
                    parts.append(bytes_to_flat(raw, info.dtype))
                for f in pending[: -2 * len(edges)]:  # bounded: two pieces an edge in flight
                    f.result()
                del pending[: -2 * len(edges)]
                _check_buffer_piece(info.name, parts, edges)
                piece = _Piece(info, param, item, a, b, parts, [
                    {key: _f32_piece(e, state_name(key, info.name), a, b)
                     for key in strategy.upward()} if param else {} for e in edges])
                new, new_state = _aggregate_piece(strategy, piece, weights, steps, base,
                                                  cloud_keys, edges, norms)
                writer.write_part(new, b >= count)
                for key, part in new_state.items():
                    state_parts[key].append(part)
            for key in cloud_keys if param else ():
                writer.write(torch.cat(state_parts[key]).reshape(info.shape))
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
                sha, check = hashed[i].result()
            require_valid(str(e.path), check)
            digests.append(sha)
        for child, record, dg in zip(children, header["provenance"]["inputs"], digests,
                                     strict=False):
            child["sha256"] = dg
            record["sha256"] = dg
        ids = [e.header["id"] for e in edges]
        screen = screen_updates(dict(zip(ids, (math.sqrt(n) for n in norms), strict=True)),
                                opts.max_update_ratio,
                                "update" if base is not None else "parameters")
        if screen.outliers and screened is None:
            writer.abort()
            return {"screening": screen}
        if base is not None or len(edges) > 1:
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


@dataclass(frozen=True)
class _Piece:
    """Elements [lo, hi) of one model tensor across the edges, with their upward state."""

    info: TensorInfo
    param: bool
    item: int  # bytes an element
    lo: int
    hi: int
    parts: list[torch.Tensor]
    ups: list[dict[str, torch.Tensor]]


def _f32_piece(ck: Checkpoint, name: str, lo: int, hi: int) -> torch.Tensor:
    """Elements [lo, hi) of a float32 state tensor (addressed by element, whatever the
    dtype of the model tensor it belongs to)."""
    info = ck.file.by_name.get(name)
    if info is None or info.dtype != "F32":
        raise FedrcError(f"{ck.path}: lacks float32 state tensor {name!r}")
    return bytes_to_flat(ck.file.read_bytes(info, lo * 4, hi * 4), "F32")


def _aggregate_piece(
    strategy: Strategy, piece: _Piece, weights: list[float], steps: list[float],
    base: Checkpoint | None, cloud_keys: tuple[str, ...], edges: list[Checkpoint],
    norms: list[float],
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One piece of one tensor across all edges: the cloud's aggregate in the stored dtype,
    and its new state pieces. Adds each edge's squared update (parameters only) to
    ``norms``."""
    info, item = piece.info, piece.item
    start = None
    state: dict[str, torch.Tensor] = {}
    if base is not None:
        start = bytes_to_flat(base.file.read_bytes(base.file.by_name[info.name],
                                                   piece.lo * item, piece.hi * item), info.dtype)
        if piece.param:
            state = {key: _f32_piece(base, state_name(key, info.name), piece.lo, piece.hi)
                     for key in cloud_keys}
    agg: WeightedMean = strategy.aggregator("cloud") if piece.param else BufferAggregate()
    for p, w, tau, up in zip(piece.parts, weights, steps, piece.ups, strict=True):
        agg.add(p, Child(w, tau, up))
    if piece.param:
        # in the stored dtype: a screen against a 10x limit needs no float64 sums, and the
        # widening copy doubled the cost of merging (never in place: p's bytes are hashed).
        # Without a base, the parameters' own norm is what can be screened.
        for i, p in enumerate(piece.parts):
            d = p - start if start is not None else p
            norms[i] += float(torch.dot(d, d)) if d.dtype in (torch.float32, torch.float64) \
                else float(torch.dot(d.float(), d.float()))
    _check_finite(agg, info.name, edges)
    fin = agg.finish(start, state, {})
    return fin.model.to(piece.parts[0].dtype), {key: fin.state[key] for key in cloud_keys} \
        if piece.param else {}


def _check_upward(edges: list[Checkpoint], strategy: Strategy) -> None:
    """Each edge carries exactly the state its strategy hands up (float32, one per
    parameter, of the parameter's shape) and the header fields its cloud rule needs."""
    for e in edges:
        for name in strategy.edge_fields:
            value = e.header.get(name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                raise ClaimError(str(e.path), name, f"{value!r}: strategy {strategy.name} "
                                 f"needs it (> 0) in every edge header (formats/checkpoint.md "
                                 "§3)")
        tensors = {t.name: t for t in e.file.tensors if t.name != SIGNATURE_TENSOR}
        want = {state_name(key, t.name): t.shape for t in tensors.values()
                if is_parameter(t.name, t.dtype in FLOATS) for key in strategy.upward()}
        have = {n for n in tensors if n.startswith(STATE_PREFIX)}
        for name in sorted(have ^ set(want)):
            raise FedrcError(f"{e.path}: {'unexpected' if name in have else 'missing'} "
                             f"state tensor {name!r} for strategy {strategy.name}")
        for name, shape in want.items():
            if tensors[name].dtype != "F32" or tensors[name].shape != shape:
                raise FedrcError(f"{e.path}: state tensor {name!r} is not float32 of its "
                                 "parameter's shape")


def _pooled_labels(edges: list[Checkpoint]) -> dict[str, Any]:
    """The label histogram pooled over the edges (FedIR's global target), when every edge
    reports one."""
    hists = [e.header.get("label_pixels") for e in edges]
    if any(h is None for h in hists):
        return {}
    classes = int(edges[0].header["model"]["num_classes"])
    for e, h in zip(edges, hists, strict=True):
        if h is not None and len(h) != classes:
            raise ClaimError(str(e.path), "label_pixels", f"has {len(h)} classes, the model "
                             f"{classes}")
    return {"label_pixels": [sum(col) for col in zip(*hists, strict=True)]}


def _check_finite(agg: WeightedMean, name: str, edges: list[Checkpoint]) -> None:
    """A NaN or infinity in any child propagates into the float64 sum (even at weight 0), so
    one check of the sum suffices; only then are the children searched for the culprit."""
    if agg.avg is None or not agg.avg.is_floating_point() or math.isfinite(float(agg.avg.sum())):
        return  # the float64 sum of float32 values cannot overflow: a finite sum is exact proof
    for e in edges:
        t = e.read(name)
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise FedrcError(f"{e.path}: tensor {name!r} has non-finite values")
    raise FedrcError(f"tensor {name!r}: the weighted sum overflows")

