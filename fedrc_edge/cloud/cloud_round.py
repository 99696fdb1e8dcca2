"""`fedrc merge`: the cloud aggregation of edge checkpoints into the next global checkpoint.

Tensors are streamed one name at a time across all edges (memory about one checkpoint plus
one tensor per edge); each edge's sha256 is computed from the same reads, in file order.
"""

from __future__ import annotations

import gc
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from ..errors import FedrcError, UsageError
from ..files.guards import check_output, check_readable
from ..formats.checkpoint import (
    META_KEY,
    STATE_PREFIX,
    Checkpoint,
    Written,
    dumps_header,
    open_checkpoint,
)
from ..formats.compressed import check_codec, open_decoded
from ..formats.header import ChildRecord, GaussianRecord, Header, ScreeningRecord
from ..formats.provenance import file_input, provenance
from ..formats.safetensors_io import StreamWriter, TensorInfo, bytes_to_flat
from ..formats.signing import (
    SIGNATURE_TENSOR,
    Roster,
    SignatureCheck,
    SigningKey,
)
from ..maths.option_values import integer, number
from ..maths.plausibility import Hold, Plausibility, cap_each
from ..maths.stats import Gaussian
from ..maths.update_floor import DEFAULT_MIN_UPDATE_SCALE
from ..maths.weight_bound import cap_weights
from ..maths.weights import ChildWeights, child_weights
from ..models import check_model_header, check_model_tensors, tensor_specs
from ..runtime.tracking import EventLog, log_merge, require_tensorboard, run_folder
from ..strategies import Strategy, is_parameter, state_name, strategy_from_json
from ..strategies.robust import RobustPlan, RobustRule, SetMeasures, group_of
from .screening import (
    ClaimError,
    Screening,
    check_base_rules,
    check_disjoint_logs,
    check_edge_claims,
    screen_updates,
)
from .streaming import CHUNK, FLOATS, Hashing, Plan, numel, stream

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
    # the screen's floor: this fraction of the base's norm, per group of tensors
    min_update_scale: float = DEFAULT_MIN_UPDATE_SCALE
    robust: RobustRule | None = None  # a robust rule in place of the weighted mean
    # self-reported n held to what its peers and its history make plausible (None: off)
    plausibility: Plausibility | None = Plausibility()
    # pieces a reader thread reads ahead (0: read in turn). Off by default: on two cores the
    # edges are already hashed on a second thread, and a third thread made the merge 5-15%
    # slower (docs/benchmarks.md, 2026-12-18); on more cores it can overlap the reads too
    prefetch: int = 0

    def __post_init__(self) -> None:
        number("--max-update-ratio", self.max_update_ratio, 0.0, low_open=True)
        number("--min-update-scale", self.min_update_scale, 0.0, 1.0)
        integer("prefetch", self.prefetch, 0)
        if self.robust is not None and self.robust.needs_start and self.base_path is None:
            raise UsageError(f"--robust {self.robust.name} measures updates: it needs --base "
                             "(the global checkpoint the edges started from)")
        if self.max_weight is not None:
            number("--max-weight", self.max_weight, 0.0, 1.0, low_open=True)
        if self.tensorboard is not None:
            require_tensorboard()


def _check_edges(edges: list[Checkpoint], roster: Roster | None, allow_shared_logs: bool,
                 base: Checkpoint | None = None) -> None:
    """Everything that can be refused from the headers alone, before any tensor is read:
    with ``base``, each edge against the base's round and rules (so that the edge that
    breaks them is named, not the honest one beside it), else against the first edge."""
    first = edges[0]
    ids: set[str] = set()
    theirs = _layout(first)
    for e in edges:
        h = e.header
        where = str(e.path)
        if h.kind != "edge":
            raise FedrcError(f"{where}: is a {h.kind} checkpoint, merge takes edge checkpoints")
        if h.stats is None:
            raise FedrcError(f"{where}: edge checkpoint has no stats")
        if h.id in ids:
            raise FedrcError(f"{where}: duplicate edge id {h.id!r}")
        ids.add(h.id)
        if roster is not None:
            fp = None if h.signer is None else h.signer.fingerprint
            roster.check(where, h.id, SignatureCheck(h.signer is not None, fp))
        if h.base is None or h.base != first.header.base:
            raise FedrcError(f"{where}: started from a different base than {first.path}")
        if base is not None and base.header.round != h.base.round:
            raise _not_the_base(base.path, h, f"this is round {base.header.round}")
        if h.model != first.header.model:
            raise FedrcError(f"{where}: model {h.model.to_json()} differs from {first.path}'s")
        if base is not None and base.header.codec is not None:
            check_codec(h, base.header.codec, where)
        elif h.codec != first.header.codec:
            check_codec(h, first.header.codec, where)
        if base is not None:  # the base's rules are the rules, not what the edges report
            check_base_rules(where, h.strategy, base.header.strategy, str(base.path))
        elif h.strategy != first.header.strategy:
            raise FedrcError(f"{where}: strategy differs from {first.path}'s")
        _check_edge_model(e, h)
        mine = _layout(e)
        if sorted(mine) != sorted(theirs):
            diff = sorted(set(mine) ^ set(theirs))[:3]
            raise FedrcError(f"{where}: tensor names, shapes or dtypes differ from "
                             f"{first.path}'s (e.g. {diff[0][0]!r})")
    if not allow_shared_logs:
        check_disjoint_logs([(str(e.path), e.header) for e in edges])


def check_edge_alone(e: Checkpoint, roster: Roster | None) -> None:
    """The checks of one edge from its header alone (kind, claims, model, tensors, its
    signer against the roster), as merge makes them: what a federation's cloud checks of
    each contribution once, before any merge reads a tensor."""
    _check_edges([e], roster, allow_shared_logs=True)


def _check_edge_model(e: Checkpoint, h: Header) -> None:
    """The edge's model record, its claims, and its model tensors against that model."""
    where = str(e.path)
    check_model_header(where, h.model)
    check_edge_claims(where, h)
    check_model_tensors(where, h.model.name, tensor_specs(h.model.name, h.model.num_classes),
                        {n: (d, s) for n, d, s in _layout(e) if not n.startswith(STATE_PREFIX)})


def _layout(e: Checkpoint) -> list[tuple[str, str, tuple[int, ...]]]:
    return [(t.name, t.dtype, t.shape) for t in e.file.tensors if t.name != SIGNATURE_TENSOR]


@dataclass(frozen=True)
class Merged(Written):
    """What ``merge`` wrote, and what it accepted without proof (``warnings``: unsigned
    edges, an unscreened single edge, screened edges left out)."""

    warnings: tuple[str, ...] = ()


def merge(
    edge_paths: Sequence[str | Path],
    out: str | Path,
    opts: MergeOptions | None = None,
) -> Merged:
    """Merge one round's edge checkpoints into the next global checkpoint.

    Refuses (exit 3) edges that fail the roster, their own claims, the model they name, or
    the update screen; ``opts.drop_outliers`` leaves screened edges out instead. The result
    carries ``warnings`` for what was accepted without proof (unsigned edges, no screen)."""
    opts = opts or MergeOptions()
    if not edge_paths:
        raise FedrcError("merge needs at least one edge checkpoint")
    with _collector_paused():
        return _merge_files(edge_paths, out, opts)


@contextmanager
def _collector_paused() -> Iterator[None]:
    """Python's cycle collector off for the merge (and back as it was after): the headers'
    parse makes tens of thousands of objects, which set off a full collection over every
    object the process holds (torch's among them), 0.15 s of a fresh process's merge of
    8 edges; the merge makes no cycles that must be freed before it ends."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _merge_files(edge_paths: Sequence[str | Path], out: str | Path, opts: MergeOptions
                 ) -> Merged:
    """``merge`` with the collector paused."""
    inputs = [*edge_paths, *([opts.base_path] if opts.base_path is not None else [])]
    check_readable(inputs, "input")
    check_output(out, inputs, opts.force)
    edges: list[Checkpoint] = []
    base: Checkpoint | None = None
    try:
        for p in edge_paths:
            edges.append(open_checkpoint(p))
        edges.sort(key=lambda e: e.header.id)
        if opts.base_path is not None:
            base = open_checkpoint(opts.base_path)
        edges = [open_decoded(e, base, opts.prefetch + 3) for e in edges]
        _check_edges(edges, opts.roster, opts.allow_shared_logs, base)
        strategy = strategy_from_json(edges[0].header.strategy.to_json(),
                                      f"{edges[0].path}: strategy")
        if base is None and strategy.needs_base():
            raise FedrcError(f"strategy {strategy.name} needs --base (the global checkpoint "
                             "the edges started from)")
        _check_upward(edges, strategy)
        res = _merge_one_thread(edges, base, strategy, out, opts)
        if opts.tensorboard is not None:
            with EventLog(run_folder(opts.tensorboard, "cloud")) as events:
                log_merge(events, res.header)
        return res
    finally:
        for e in edges:
            e.close()
        if base is not None:
            base.close()


def _not_the_base(path: str | Path, head: Header, why: str) -> FedrcError:
    """The one refusal of a ``--base`` that is not the global the edges started from."""
    assert head.base is not None  # _check_edges
    return FedrcError(f"{path}: is not the base the edges started from (they started from "
                      f"round {head.base.round}, sha256 {head.base.sha256}; {why})")


def _check_base(base: Checkpoint, head: Header, sha: str) -> None:
    """The base's sha256, hashed from the very reads the merge made of it, is the one the
    edges started from (its signature was verified with the edges')."""
    assert head.base is not None  # _check_edges
    if sha != head.base.sha256:
        raise _not_the_base(base.path, head, f"this is round {base.header.round}, "
                                             f"sha256 {sha}")


def _check_base_layout(base: Checkpoint, head: Header, order: list[TensorInfo]) -> None:
    """The base holds every model tensor as the edges do (its bytes are read beside
    theirs); a file that does not is not their base, said before any piece is read."""
    for t in order:
        mine = base.file.by_name.get(t.name)
        if mine is None or (mine.dtype, mine.shape) != (t.dtype, t.shape):
            raise _not_the_base(base.path, head, f"its tensor {t.name!r} is not theirs")


def _merge_one_thread(edges: list[Checkpoint], base: Checkpoint | None, strategy: Strategy,
                      out: str | Path, opts: MergeOptions) -> Merged:
    """The merge with one torch thread: the second core hashes the inputs, and torch's
    intra-op threads fighting that thread for it made merging twice as slow."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _merge_screened(edges, base, strategy, out, opts)
    finally:
        torch.set_num_threads(threads)


def _merge_warnings(edges: list[Checkpoint], base: Checkpoint | None, opts: MergeOptions
                    ) -> list[str]:
    """What this merge accepts without proof, said before it starts."""
    warnings = []
    unsigned = [e.header.id for e in edges if e.header.signer is None]
    if opts.roster is None and unsigned:
        warnings.append(f"accepted {len(unsigned)} unsigned edge(s) without a roster "
                        f"({', '.join(unsigned)}); pass --trusted-keys to require signatures")
    if len(edges) == 1:
        warnings.append("one edge: its update is not screened (the screen compares edges "
                        "with each other); merge a round's edges together")
    if base is None:
        warnings.append("no --base: merged by the strategy the edges report "
                        f"({edges[0].header.strategy.name}, its parameters and bound as they "
                        "state them); pass --base to hold them to the global's rules")
    if base is None and len(edges) > 1:
        warnings.append("no --base: screened each edge's parameter norm |edge| against the "
                        "median of the others' (catches a scaled model, not a poisoned update "
                        "of normal size); pass --base to screen updates |edge - base|")
    return warnings


def _merge_screened(edges: list[Checkpoint], base: Checkpoint | None, strategy: Strategy,
                    out: str | Path, opts: MergeOptions) -> Merged:
    """Merge, screening update norms in the same pass; when an edge is screened out, the
    pass is aborted and (with ``drop_outliers``) redone without it, with the aborted pass's
    measures of the edges kept (so clip's bounds are known: two passes at most). Clip runs
    in the one pass and is redone with the pass's norms only if some edge is over its
    bound; Multi-Krum gets its distances from a first pass, which screens too."""
    warnings = _merge_warnings(edges, base, opts)
    measures, screened = None, None
    if opts.robust is not None and opts.robust.needs_distances:
        measures = _measure(edges, base, opts)
        screened = _screen(measures, edges, base, opts)
        if screened.outliers:
            edges, measures = _kept(edges, screened, measures, opts, warnings)
    checked = opts.robust.check_children(len(edges)) if opts.robust is not None else []
    done = _merge(edges, base, strategy, out, opts, screened, measures)
    if done.written is None and screened is None and done.screen.outliers:
        screened = done.screen
        assert done.seen is not None  # the aborted pass measured every edge
        edges, measures = _kept(edges, screened, done.seen, opts, warnings)  # clip's bounds
        if opts.robust is not None:  # the rule acts on the edges kept
            checked = opts.robust.check_children(len(edges))
        done = _merge(edges, base, strategy, out, opts, screened, measures)
    if done.written is None:  # clip: an edge is over the bound the pass measured
        done = _merge(edges, base, strategy, out, opts, screened or done.screen, done.seen)
    assert done.written is not None  # a pass with the set's measures is never redone
    return Merged(**vars(done.written), warnings=tuple(warnings + checked))


def _kept(edges: list[Checkpoint], screen: Screening, measures: SetMeasures,
          opts: MergeOptions, warnings: list[str]) -> tuple[list[Checkpoint], SetMeasures]:
    """The edges the screen kept and their measures from the pass that screened them (no
    second read to measure them again)."""
    kept = _without_outliers(edges, screen, opts, warnings)
    return kept, measures.keep([edges.index(e) for e in kept])


def _without_outliers(edges: list[Checkpoint], screen: Screening, opts: MergeOptions,
                      warnings: list[str]) -> list[Checkpoint]:
    """The edges the screen kept (with ``drop_outliers``); the worst outlier refused
    otherwise."""
    if not opts.drop_outliers:
        worst = max(screen.outliers, key=lambda i: screen.reasons[i][1])
        group, ratio = screen.reasons[worst]
        path = next(e.path for e in edges if e.header.id == worst)
        what = "update" if screen.measure == "update" else "parameters"
        gs = screen.groups[group]
        raise ClaimError(str(path), what if group == "parameters" else f"{what} of {group}",
                         f"norm {gs.norms[worst]:.6g} is {ratio:.3g}x the lower median of the "
                         f"edges' ({gs.yardstick:.6g}; limit {screen.ratio_limit:g}, "
                         "--max-update-ratio); pass --drop-outliers to leave it out")
    kept = [e for e in edges if e.header.id not in screen.outliers]
    if not kept:
        raise FedrcError("every edge was screened out")
    warnings.append(f"left out screened edge(s): {', '.join(screen.outliers)}")
    return kept


def _measure(edges: list[Checkpoint], base: Checkpoint | None, opts: MergeOptions
             ) -> SetMeasures:
    """The first pass of Multi-Krum: every edge's update norms and pairwise distances in
    pieces, the edges read once more than a plain merge."""
    assert opts.robust is not None
    measures = SetMeasures(len(edges), opts.robust.needs_distances)
    for info in edges[0].file.tensors:
        if info.name.startswith(STATE_PREFIX) or info.name == SIGNATURE_TENSOR:
            continue
        group = group_of(info.name, info.dtype in FLOATS)
        if group is None:
            continue
        item = info.nbytes // max(numel(info.shape), 1) if info.nbytes else 1
        count = numel(info.shape)
        for a in range(0, max(count, 1), CHUNK):
            b = min(count, a + CHUNK)
            parts = [bytes_to_flat(e.file.read_bytes(e.file.by_name[info.name], a * item,
                                                     b * item), info.dtype) for e in edges]
            start = None if base is None else bytes_to_flat(base.file.read_bytes(
                base.file.by_name[info.name], a * item, b * item), info.dtype)
            measures.add(group, parts, start)
    measures.set_floors(opts.min_update_scale)
    return measures


def _screen(measures: SetMeasures, edges: list[Checkpoint], base: Checkpoint | None,
            opts: MergeOptions) -> Screening:
    """The update screen over the measures of a pass."""
    ids = [e.header.id for e in edges]
    return screen_updates({g: dict(zip(ids, measures.norm(g), strict=True))
                           for g in measures.norms}, opts.max_update_ratio, measures.floors,
                          "update" if base is not None else "parameters")


@dataclass(frozen=True)
class _Pass:
    """One pass over the edges: the checkpoint written, or (None) the screen or the clip
    bound that stopped it before its header was written, with what the pass measured."""

    written: Written | None
    screen: Screening
    seen: SetMeasures | None = None


def _counter_room(h: Header) -> int | None:
    """What an edge's reported training can add to a counter: its vehicles' steps, summed;
    None when no vehicle reports steps (optional for other writers: formats/checkpoint.md)."""
    steps = [c.steps for c in h.children if c.steps is not None]
    return math.ceil(sum(steps)) if steps else None


def _holds(edges: list[Checkpoint], stats: list[Gaussian], base: Checkpoint | None,
           opts: MergeOptions) -> list[Hold | None]:
    """Each edge's n against its peers' and the base's record of it (the round before)."""
    if opts.plausibility is None:
        return [None] * len(edges)
    before = {} if base is None else {c.id: c.n for c in base.header.children
                                      if c.kind == "edge"}
    return opts.plausibility.holds([g.n for g in stats],
                                   [before.get(e.header.id) for e in edges])


def _plan(edges: list[Checkpoint], strategy: Strategy, opts: MergeOptions,
          chosen: list[float], holds: list[Hold | None]) -> Plan:
    weights = strategy.bound(chosen)
    if opts.max_weight is not None:
        weights = cap_weights(weights, opts.max_weight)
    if any(holds):  # a held edge takes at most its plausible share
        total = sum(h.plausible if h is not None else _edge_gaussian(e).n
                    for e, h in zip(edges, holds, strict=True))
        weights = cap_each(weights, [h.plausible / total if h else 1.0 for h in holds])
    steps = [float(e.header.steps or 0) for e in edges]
    order = [t for t in edges[0].file.tensors if not t.name.startswith(STATE_PREFIX)]
    cloud_keys = strategy.node_state("cloud")
    specs: list[tuple[str, str, tuple[int, ...]]] = []
    for t in order:
        specs.append((t.name, t.dtype, t.shape))
        if is_parameter(t.name, t.dtype in FLOATS):
            specs += [(state_name(key, t.name), "F32", t.shape) for key in cloud_keys]
    room = [_counter_room(e.header) for e in edges]
    held = {e.header.id: h for e, h in zip(edges, holds, strict=True) if h is not None}
    return Plan(weights, chosen, steps, order, specs, cloud_keys, room, held)


def _merge(edges: list[Checkpoint], base: Checkpoint | None, strategy: Strategy,
           out: str | Path, opts: MergeOptions, screened: Screening | None,
           measures: SetMeasures | None) -> _Pass:
    """One pass: the global's header (edge hashes to come), every tensor streamed in
    pieces, the edges' hashes and signatures from the same reads, the screen, then the
    header written last. ``measures``: the set's, for a rule that needs them first."""
    stats = [_edge_gaussian(e) for e in edges]
    holds = _holds(edges, stats, base, opts)
    cw = child_weights([g if h is None else replace(g, n=h.plausible)
                        for g, h in zip(stats, holds, strict=True)])
    if strategy.needs_start_loss:  # every edge has one (_check_upward)
        cw = replace(cw, losses=[float(e.header.start_loss or 0.0) for e in edges])
    assert edges[0].header.base is not None  # _check_edges
    plan = _plan(edges, strategy, opts,
                 strategy.chosen_weights(cw, edges[0].header.base.round + 1), holds)
    robust = _robust_plan(opts.robust, measures, plan, edges)
    header = _global_header(edges, base, stats, cw, plan, strategy, opts)
    if base is not None:
        _check_base_layout(base, edges[0].header, plan.order)
    hashing = Hashing([*edges, *([base] if base is not None else [])], plan.order,
                      depth=opts.prefetch + 3)
    writer = None
    try:
        writer = StreamWriter(out, plan.specs, {META_KEY: dumps_header(header)},
                              force=opts.force, signer=opts.sign_key,
                              reserve=_SCREEN_ROOM * (len(edges) + 2))
        seen = stream(edges, base, strategy, plan, hashing, writer, robust, opts.prefetch)
        digests = hashing.digests()
        if base is not None:
            _check_base(base, edges[0].header, digests.pop())
        seen.set_floors(opts.min_update_scale)
        screen = _screen(seen, edges, base, opts)
        if screen.outliers and screened is None:
            writer.abort()
            return _Pass(None, screen, seen)
        if robust is not None and measures is None and opts.robust is not None \
                and opts.robust.needs_start:
            # clip, optimistically in one pass: right if no edge is over the bound
            robust = opts.robust.plan(seen, plan.weights, [e.header.id for e in edges])
            if any(x < 1.0 for scales in robust.scales.values() for x in scales):
                writer.abort()
                return _Pass(None, screen, seen)
        header = _with_digests(header, digests)
        if base is not None or len(edges) > 1:
            header = replace(header, screening=_screening_record(
                screened or screen, opts, plan, robust))
        out_sha = writer.finish({META_KEY: dumps_header(header)}, digest=True)
        assert out_sha is not None
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        hashing.close()
    return _Pass(Written(str(out), out_sha, header), screen)


def _edge_gaussian(e: Checkpoint) -> Gaussian:
    """An edge's Gaussian (its claims were checked by ``_check_edges``)."""
    assert e.header.stats is not None
    return Gaussian.from_json(e.header.stats.to_json(), f"{e.path}: stats")


def _global_header(edges: list[Checkpoint], base: Checkpoint | None, stats: list[Gaussian],
                   cw: ChildWeights, plan: Plan, strategy: Strategy, opts: MergeOptions
                   ) -> Header:
    """The global's header, each edge's sha256 a placeholder until the pass has read it."""
    head = edges[0].header
    assert head.base is not None  # _check_edges
    children = tuple(
        ChildRecord(e.header.id, "edge", g.n, g.mean, g.var, d, w, pr, sha256=_PLACEHOLDER,
                    uncapped_weight=u if _bounded(strategy, opts) or plan.held else None,
                    start_loss=e.header.start_loss)
        for e, g, d, w, pr, u in zip(edges, stats, cw.distances, plan.weights,
                                     cw.proportion, plan.chosen, strict=True))
    inputs = [file_input("edge", e.path, _PLACEHOLDER) for e in edges]
    if base is not None:
        inputs.append(file_input("base", base.path, head.base.sha256))
    config = {"weighting": strategy.weighting, "edges": len(edges),
              "max_update_ratio": opts.max_update_ratio, "drop_outliers": opts.drop_outliers,
              "max_weight": opts.max_weight}
    p = cw.parent
    return Header(
        kind="global", id="cloud", round=head.base.round + 1, model=head.model,
        strategy=head.strategy if base is None else base.header.strategy,  # the same, checked
        stats=GaussianRecord(p.n, p.mean, p.var), children=children,
        label_pixels=_pooled_labels(edges), base=head.base,
        provenance=provenance(config, inputs, seed=None),
        signer=None if opts.sign_key is None else opts.sign_key.signer_record(),
        codec=head.codec if base is None or base.header.codec is None else base.header.codec)


def _bounded(strategy: Strategy, opts: MergeOptions) -> bool:
    """Whether a bound applies to the edges' weights (the strategy's or ``--max-weight``)."""
    return strategy.max_weight is not None or opts.max_weight is not None


def _with_digests(header: Header, digests: list[str]) -> Header:
    """The header with each edge's sha256 in its child record and its input record."""
    children = tuple(replace(c, sha256=d) for c, d in zip(header.children, digests,
                                                          strict=True))
    edges = header.provenance.inputs[:len(digests)]  # the edges first, then the base
    inputs = (*(replace(i, sha256=d) for i, d in zip(edges, digests, strict=True)),
              *header.provenance.inputs[len(digests):])
    return replace(header, children=children,
                   provenance=replace(header.provenance, inputs=inputs))


def _robust_plan(rule: RobustRule | None, measures: SetMeasures | None, plan: Plan,
                 edges: list[Checkpoint]) -> RobustPlan | None:
    """The robust rule's decisions for this pass (None: the plain weighted mean)."""
    if rule is None:
        return None
    ids = [e.header.id for e in edges]
    return rule.plan(measures or SetMeasures(len(edges)), plan.weights, ids)


_SCREEN_ROOM = 768  # header bytes reserved per edge for the screening record


def _screening_record(screen: Screening, opts: MergeOptions, plan: Plan,
                      robust: RobustPlan | None) -> ScreeningRecord:
    weights, chosen = plan.weights, plan.chosen
    params = screen.groups.get("parameters")
    return ScreeningRecord(
        measure=screen.measure, max_update_ratio=screen.ratio_limit,
        update_norms=screen.norms, outliers=tuple(screen.outliers),
        dropped=tuple(screen.outliers), max_weight=opts.max_weight, capped=weights != chosen,
        ratios_to_median=screen.ratios,
        yardstick=params.yardstick if params is not None else None,
        min_update_scale=opts.min_update_scale,
        buffers={g: gs.to_json() for g, gs in screen.groups.items() if g != "parameters"},
        robust=robust.record if robust is not None else None,
        held={k: h.to_json() for k, h in plan.held.items()} or None)


def _check_upward(edges: list[Checkpoint], strategy: Strategy) -> None:
    """Each edge carries exactly the state its strategy hands up (float32, one per
    parameter, of the parameter's shape) and the header fields its cloud rule needs."""
    for e in edges:
        for name in strategy.required_edge_fields():
            value = getattr(e.header, name)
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


def _pooled_labels(edges: list[Checkpoint]) -> tuple[int, ...] | None:
    """The label histogram pooled over the edges (FedIR's global target), when every edge
    reports one."""
    hists = [e.header.label_pixels for e in edges]
    if any(h is None for h in hists):
        return None
    classes = edges[0].header.model.num_classes
    for e, h in zip(edges, hists, strict=True):
        if h is not None and len(h) != classes:
            raise ClaimError(str(e.path), "label_pixels", f"has {len(h)} classes, the model "
                             f"{classes}")
    return tuple(sum(col) for col in zip(*(h for h in hists if h is not None), strict=True))

