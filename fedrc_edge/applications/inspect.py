"""`fedrc inspect`: what a .fedrc checkpoint or an MCAP vehicle log holds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import FedrcError
from ..files import storage
from ..files.sniff import SNIFF_BYTES, known_kind
from ..formats.checkpoint import open_checkpoint
from ..vehicle_logs.limits import DEFAULT_LIMITS, DecodeLimits

MCAP_MAGIC = b"\x89MCAP0\r\n"


def inspect_file(file: str | Path, limits: DecodeLimits = DEFAULT_LIMITS
                 ) -> tuple[dict[str, Any], str]:
    """Describe a checkpoint or a vehicle log (a local path or a URL), told apart by their
    content (the first bytes), never by the name; a file that is neither says what it is
    where it can (a Git LFS pointer, an image, a pickle) and which formats were tried."""
    path = storage.location(file)
    if not storage.is_file(path):
        if storage.is_dir(path):
            raise FedrcError(f"{path}: is a folder; inspect takes one .fedrc or .mcap file")
        raise FedrcError(f"{path}: no such file")
    with storage.Source(path, prefetch=False) as src:
        head = src.pread(SNIFF_BYTES, 0)
    if head.startswith(MCAP_MAGIC):
        from ..vehicle_logs.inspect import inspect_log

        return inspect_log(path, limits=limits)
    if len(head) < 8:
        raise FedrcError(f"{path}: is {len(head)} bytes long: not an MCAP file, nor a .fedrc "
                         "checkpoint")
    kind = known_kind(head)
    if kind is not None:
        raise FedrcError(f"{path}: is {kind}: not an MCAP file, nor a .fedrc checkpoint")
    if len(head) < 9 or head[8:9] != b"{":  # safetensors: u64 header length, then JSON
        raise FedrcError(f"{path}: not an MCAP file (no MCAP magic), nor a .fedrc checkpoint "
                         f"(no safetensors JSON header); its first bytes are {head[:16]!r}")
    return inspect_checkpoint(path)  # a safetensors header: judged as the checkpoint it is


def inspect_checkpoint(path: storage.Location) -> tuple[dict[str, Any], str]:
    with open_checkpoint(path) as ck:
        h = ck.header
        model_tensors = ck.model_names
        state_tensors = ck.state_names
        params = sum(_numel(ck.file.by_name[n].shape) for n in model_tensors)
        sha, sig = ck.hash_and_verify()
        size = ck.file.size
    doc = {"path": str(path), "sha256": sha, "bytes": size,
           "tensors": len(model_tensors), "state_tensors": len(state_tensors),
           "values": params, "signature": sig.to_json(), "header": h.to_json()}
    m = h.model
    lines = [
        f"{path}: {h.kind} checkpoint '{h.id}', round {h.round}",
        f"  model     {m.name} ({m.num_classes} classes, {m.label_space}, "
        f"input {m.input_size[0]}x{m.input_size[1]}), {len(model_tensors)} tensors, "
        f"{params:,} values",
        "  strategy  " + ", ".join(f"{k}={v}" for k, v in h.strategy.to_json().items()),
    ]
    if state_tensors:
        lines.append(f"  state     {len(state_tensors)} tensors")
    if sig.signed:
        lines.append(f"  signed    by sha256:{sig.fingerprint}: "
                     + ("signature verifies" if sig.valid else f"INVALID ({sig.reason})"))
    else:
        lines.append("  signed    no" + (f" ({sig.reason})" if sig.reason else ""))
    if h.stats:
        st = h.stats
        lines.append(f"  stats     n={st.n} mean={st.mean:.4f} var={st.var:.4f} "
                     "(var: the paper's delta^2, the variance of the node's mean, which falls "
                     "as it pools more images)")
    lines.append("  base      " + (f"round {h.base.round} sha256 {h.base.sha256}"
                                   if h.base else "none"))
    bound = h.strategy.to_json().get("max_weight")
    if bound is not None:
        lines.append(f"  bound     no child above weight {bound} (raised to 1/K for K "
                     "children); before: the weighting's weight")
    held = dict(h.screening.held or {}) if h.screening is not None else {}
    for ident, rec in held.items():
        r = rec if isinstance(rec, dict) else {}
        lines.append(f"  held      {ident}: n={r.get('n')} weighed as {r.get('plausible_n')} "
                     f"({r.get('why')}); its weight at most that share")
    for c in h.children:
        before = "" if c.uncapped_weight is None else f" (before {c.uncapped_weight:.4f})"
        loss = "" if c.start_loss is None else f" start_loss={c.start_loss:.4f}"
        lines.append(f"  {c.kind:<8}  {c.id:<16} n={c.n:<6} mean={c.mean:.4f} "
                     f"var={c.var:.4f} D_B={c.distance:.3e} weight={c.weight:.4f}{before} "
                     f"proportion={c.proportion:.4f}{loss}")
    p = h.provenance
    lines.append(f"  written   {p.created_at} by {p.tool} {p.version} "
                 f"(torch {p.torch}, {p.device})")
    lines.append(f"  command   {p.command}")
    return doc, "\n".join(lines)


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n
