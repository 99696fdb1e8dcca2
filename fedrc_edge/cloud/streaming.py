"""The merge's one pass over the edges' tensors, piece by piece (``cloud_round.merge``):
a reader thread reads, hashes and decodes the next pieces while this thread aggregates one
across the edges with the strategy's node aggregation (and a robust rule), and writes it.
Each edge's sha256 comes from the same reads, on a second thread (``HashQueue``), helped by
the reading thread when it falls behind.
"""

from __future__ import annotations

import hashlib
import queue
import struct
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import torch

from ..codecs.base import RowsDecoder
from ..errors import ClaimError, FedrcError
from ..formats.checkpoint import Checkpoint
from ..formats.compressed import DecodedFile, rows_decoder
from ..formats.safetensors_io import StreamWriter, TensorInfo, bytes_to_flat
from ..formats.signing import SIGNATURE_TENSOR, check_signature, require_valid
from ..maths.plausibility import Hold
from ..strategies import Strategy, is_parameter, state_name
from ..strategies.node import NodeAggregation
from ..strategies.robust import RobustPlan, SetMeasures, group_of
from ..strategies.workspace import Workspace
from .hash_queue import HashQueue

CHUNK = 1 << 18  # elements a piece: the float64 accumulator stays in cache across edges
FLOATS = ("F64", "F32", "F16", "BF16")
SMALL = 1 << 16  # bytes: smaller pieces are hashed together (``Hashing``)


@dataclass(frozen=True)
class Plan:
    """How the edges combine: the cloud's weights (capped, and as chosen), their steps,
    the model tensors in file order, and every tensor the global will hold."""

    weights: list[float]
    chosen: list[float]
    steps: list[float]
    order: list[TensorInfo]
    specs: list[tuple[str, str, tuple[int, ...]]]
    cloud_keys: tuple[str, ...]
    # per edge, what its reported training can add to an integer buffer (BatchNorm's
    # num_batches_tracked): the optimizer steps its vehicles report, summed (None: none
    # reported, and the edge's counters are taken as the base's)
    counter_room: list[int | None] | None = None
    held: dict[str, Hold] = field(default_factory=dict)  # by edge id: n held to plausible


def stream(edges: list[Checkpoint], base: Checkpoint | None, strategy: Strategy,
            plan: Plan, hashing: Hashing, writer: StreamWriter,
            robust: RobustPlan | None, prefetch: int) -> SetMeasures:
    """Every model tensor in pieces across the edges, aggregated and written in file order
    (the cloud's state after its parameter); returns each edge's update norms by group.
    With ``prefetch`` > 0 a reader thread reads, hashes and decodes the next pieces (at most
    ``prefetch`` in flight) while this thread aggregates one: file reads, sha256 and torch
    all release the GIL, so on two cores they overlap."""
    norms = SetMeasures(len(edges))
    workspace = Workspace()
    state_parts: dict[str, list[torch.Tensor]] = {}
    pieces_of = _pieces(edges, base, strategy, plan, hashing,
                        mean=None if robust is not None else "lazy" if prefetch == 0
                        else "ahead")
    with _Prefetch(pieces_of, prefetch) as pieces:
        for piece in pieces:
            info = piece.info
            if piece.lo == 0:
                state_parts = {k: [] for k in plan.cloud_keys} \
                    if is_parameter(info.name, info.dtype in FLOATS) else {}
            _check_buffer_piece(info.name, piece.parts, edges)
            if piece.start is not None and plan.counter_room is not None \
                    and info.dtype not in FLOATS:
                _check_counter_piece(info.name, piece.parts, piece.start, plan.counter_room,
                                     edges)
            new, new_state = _aggregate_piece(strategy, piece, plan, edges, norms, robust,
                                              workspace)
            writer.write_part(new, piece.last)
            for key, part in new_state.items():
                state_parts[key].append(part)
            if piece.last:
                for key in state_parts:
                    writer.write(torch.cat(state_parts[key]).reshape(info.shape))
    return norms


def _pieces(edges: list[Checkpoint], base: Checkpoint | None, strategy: Strategy,
            plan: Plan, hashing: Hashing, mean: str | None = None) -> Iterator[_Piece]:
    """The pieces of every model tensor in file order, each edge's bytes hashed as read,
    with the base's piece and state beside them (compressed edges' pieces decoded
    together: ``_Rows``; for a weighted mean, ``mean`` ``lazy``: each edge's row decoded
    only as it is added (``_Lazy``), ``ahead``: decoded here, on the reader thread, with
    each update's norm)."""
    rows = _Rows.of(edges, hashing.depth)
    for info in plan.order:
        param = is_parameter(info.name, info.dtype in FLOATS)
        item = info.nbytes // max(numel(info.shape), 1) if info.nbytes else 1
        count = numel(info.shape)
        for a in range(0, max(count, 1), CHUNK):
            b = min(count, a + CHUNK)
            start, state = None, {}
            if base is not None:  # first: a compressed edge's piece is the base's plus its delta
                start = hashing.read(len(edges), base, info, a * item, b * item)
            later, squares = None, None
            if rows is not None and start is not None and rows.encoded(info.name):
                parts, later, squares = rows.piece(info.name, a, b, start, mean)
            else:
                parts = [_edge_piece(hashing, i, e, info, a, b, item, start)
                         for i, e in enumerate(edges)]
            if base is not None:
                if param:
                    state = {key: _f32_piece(base, state_name(key, info.name), a, b)
                             for key in plan.cloud_keys}
            hashing.bound()
            yield _Piece(info, item, a, b, b >= count, parts, [
                {key: _f32_piece(e, state_name(key, info.name), a, b)
                 for key in strategy.upward()} if param else {} for e in edges], start, state,
                later, squares)


def _edge_piece(hashing: Hashing, i: int, e: Checkpoint, info: TensorInfo, a: int, b: int,
                item: int, start: torch.Tensor | None) -> torch.Tensor:
    """Elements [a, b) of edge ``i``'s tensor: read (and hashed), or for a tensor a codec
    stores, the base's piece plus the decoded delta's (formats/codecs.md)."""
    view = e.file
    if isinstance(view, DecodedFile) and view.encoded(info.name):
        return view.piece(info.name, a, b, start)
    return hashing.read(i, e, info, a * item, b * item)


class _Rows:
    """Compressed edges' pieces of an encoded tensor decoded side by side, into rows of
    one buffer (several, reused in turn as the read buffers are: ``depth``), one codec
    operation a piece for all edges (``rows_decoder``)."""

    def __init__(self, views: list[DecodedFile], depth: int) -> None:
        self.views, self.depth = views, depth
        self.buffers = [torch.empty(0) for _ in range(depth)]
        self.turn = 0
        self.workspace = Workspace()
        self.current: tuple[str, RowsDecoder] | None = None  # the tensor being read
        self.row = torch.empty(0)

    @classmethod
    def of(cls, edges: list[Checkpoint], depth: int) -> _Rows | None:
        """For edges that are all compressed views, else None (pieces read an edge at a
        time)."""
        views = [e.file for e in edges]
        if not all(isinstance(v, DecodedFile) for v in views):
            return None
        return cls([v for v in views if isinstance(v, DecodedFile)], depth)

    def encoded(self, name: str) -> bool:
        return all(v.encoded(name) for v in self.views)

    def decoder(self, name: str) -> RowsDecoder:
        """Tensor ``name``'s decoder, kept while its pieces are read."""
        if self.current is None or self.current[0] != name:
            self.current = None  # the last tensor's decoder, freed before the next is made
            self.current = (name, rows_decoder(self.views, name, self.workspace))
        return self.current[1]

    def _out(self, lo: int, hi: int) -> torch.Tensor:
        self.turn = (self.turn + 1) % self.depth
        n = len(self.views) * (hi - lo)
        if self.buffers[self.turn].numel() < n:
            self.buffers[self.turn] = torch.empty(max(n, len(self.views) * CHUNK))
        return self.buffers[self.turn][:n].view(len(self.views), hi - lo)

    def decode(self, name: str, lo: int, hi: int, start: torch.Tensor) -> list[torch.Tensor]:
        """Every edge's value of the piece, rows of one buffer."""
        out = self._out(lo, hi)
        return list(self.decoder(name).values_into(lo, hi, start.float(), out).unbind(0))

    def decode_measured(self, name: str, lo: int, hi: int, start: torch.Tensor
                        ) -> tuple[list[torch.Tensor], list[float]]:
        """``decode``'s rows, and each edge's squared update norm of the piece."""
        out = self._out(lo, hi)
        squares = self.decoder(name).values_and_norms_into(lo, hi, start.float(), out)
        return list(out.unbind(0)), squares

    def piece(self, name: str, lo: int, hi: int, start: torch.Tensor, mean: str | None
              ) -> tuple[list[torch.Tensor], _Lazy | None, list[float] | None]:
        """The piece as ``_pieces``' ``mean`` asks: the rows to decode as added, the rows
        with their norms, or the rows alone (a robust rule's)."""
        if mean == "lazy":
            return [], self.lazy(name, lo, hi, start), None
        if mean == "ahead":
            parts, squares = self.decode_measured(name, lo, hi, start)
            return parts, None, squares
        return self.decode(name, lo, hi, start), None, None

    def lazy(self, name: str, lo: int, hi: int, start: torch.Tensor) -> _Lazy:
        """The piece's rows, each decoded when the weighted mean adds it (one buffer: the
        main thread adds them in turn)."""
        if self.row.numel() < hi - lo:
            self.row = torch.empty(max(hi - lo, CHUNK))
        return _Lazy(self.decoder(name), lo, hi, start.float(), self.row[:hi - lo])


class _Prefetch:
    """Items of an iterator produced on a thread, at most ``depth`` ahead (0: here, in
    turn). The producer's error is raised here; leaving early stops the producer."""

    def __init__(self, items: Iterator[_Piece], depth: int) -> None:
        self.items, self.depth = items, depth
        self.queue: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=max(depth, 1))
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None

    def __enter__(self) -> Iterator[_Piece]:
        if self.depth == 0:
            return self.items
        self.thread = threading.Thread(target=self._produce, name="fedrc-merge-reader",
                                       daemon=True)
        self.thread.start()
        return self._consume()

    def _produce(self) -> None:
        try:
            for item in self.items:
                if not self._put(("item", item)):
                    return
            self._put(("done", None))
        except BaseException as exc:  # handed to the consumer, raised there
            self._put(("error", exc))

    def _put(self, entry: tuple[str, Any]) -> bool:
        while not self.stop.is_set():
            try:
                self.queue.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _consume(self) -> Iterator[_Piece]:
        while True:
            kind, value = self.queue.get()
            if kind == "done":
                return
            if kind == "error":
                raise value
            yield value

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join()


class Hashing:
    """Each input's sha256 (the edges', then the base's) from the reads the merge makes
    anyway, on a second thread (the reading thread lends a hand whenever it would wait
    for it: ``HashQueue``): an input laid out as the first edge is hashed as its pieces
    are read (header first, its signature last), so the bytes aggregated are the bytes
    hashed; any other input is hashed by a read of its own.

    Pieces are read into buffers reused in turn, ``depth`` an edge (a fresh buffer a piece
    cost its zeroing and the kernel's page faults, a tenth of the merge): a piece's buffer
    is read again ``depth`` pieces later, when it has been hashed (``bound``) and
    aggregated (the reader thread runs at most ``prefetch`` pieces ahead: ``depth`` =
    ``prefetch`` + 3). Pieces under ``small`` bytes (a model's biases and BatchNorm
    tensors, two thirds of its pieces) are read into buffers of their own and handed to
    the hashing thread with the edge's next piece, or once they add up to ``small``: one
    task a piece cost the thread's hand-over, 40 µs, more than hashing them, and left the
    hashing thread idle a tenth of the merge."""

    def __init__(self, edges: list[Checkpoint], order: list[TensorInfo], depth: int = 3,
                 small: int | None = None) -> None:
        """``edges``: every input, in the order their pieces are read (the base last)."""
        self.depth, self.small = depth, SMALL if small is None else small
        self.held: list[list[memoryview]] = [[] for _ in edges]  # small pieces to hash
        self.held_bytes = [0] * len(edges)
        self.buffers: list[list[bytearray]] = [[] for _ in edges]
        self.turns = [0] * len(edges)
        self.edges = edges
        self.inline = [_same_layout(e, order) for e in edges]
        self.hashers = [hashlib.sha256() for _ in edges]
        self.queue = HashQueue()
        self.prefixes: dict[int, Any] = {}
        for e, hs, ok in zip(edges, self.hashers, self.inline, strict=True):
            if ok:
                hs.update(struct.pack("<Q", len(e.file.header_bytes)) + e.file.header_bytes)
        self.pool = ThreadPoolExecutor(max_workers=1)  # its thread starts only if used
        self.apart = {i: self.pool.submit(e.hash_and_verify)
                      for i, (e, ok) in enumerate(zip(edges, self.inline, strict=True))
                      if not ok}

    def read(self, i: int, e: Checkpoint, info: TensorInfo, lo: int, hi: int
             ) -> torch.Tensor:
        """Bytes [lo, hi) of a tensor of input ``i``, hashed (if inline) and decoded."""
        size = hi - lo
        if size < self.small:
            raw = e.file.read_into(e.file.by_name[info.name], lo, memoryview(bytearray(size)))
            if self.inline[i]:
                self.held[i].append(raw)
                self.held_bytes[i] += size
                if self.held_bytes[i] >= self.small:
                    self._hash(i)
            return bytes_to_flat(raw, info.dtype)
        raw = e.file.read_into(e.file.by_name[info.name], lo, self._buffer(i, size))
        if self.inline[i]:
            self.held[i].append(raw)
            self._hash(i)
        return bytes_to_flat(raw, info.dtype)

    def _hash(self, i: int) -> None:
        """Edge ``i``'s pieces held so far, to its hash, in order."""
        parts, self.held[i], self.held_bytes[i] = self.held[i], [], 0
        self.queue.submit(i, partial(_update, self.hashers[i], parts))

    def _buffer(self, i: int, size: int) -> memoryview:
        """Edge ``i``'s next buffer in turn, ``size`` bytes of it."""
        ring, turn = self.buffers[i], self.turns[i] % self.depth
        self.turns[i] += 1
        if turn == len(ring):
            ring.append(bytearray(size))
        elif len(ring[turn]) < size:
            ring[turn] = bytearray(size)
        return memoryview(ring[turn])[:size]

    def bound(self) -> None:
        """At most two pieces an edge waiting to be hashed (memory stays bounded, and a
        buffer is hashed before it is read into again)."""
        self.queue.bound(2 * sum(self.inline))

    def digests(self) -> list[str]:
        """Every input's sha256, each signature verified (a failing one refused)."""
        for i, (e, hs, ok) in enumerate(zip(self.edges, self.hashers, self.inline,
                                            strict=True)):
            if self.held[i]:
                self._hash(i)
            sig = e.signature()
            if ok and sig is not None:
                self.queue.submit(i, partial(_snapshot_then_update, self.prefixes, i, hs, sig))
        self.queue.bound(0)
        out = []
        for i, (e, hs, ok) in enumerate(zip(self.edges, self.hashers, self.inline,
                                            strict=True)):
            if ok:
                sig = e.signature()
                prefix = self.prefixes[i] if sig is not None else hs
                check = check_signature(e.header.signer, sig, prefix.digest())
                sha = hs.hexdigest()
            else:
                sha, check = self.apart[i].result()
            require_valid(str(e.path), check)
            out.append(sha)
        return out

    def close(self) -> None:
        self.queue.close()
        self.pool.shutdown(wait=True)


def _update(hs: Any, parts: list[memoryview]) -> None:
    for part in parts:
        hs.update(part)


def _snapshot_then_update(prefixes: dict[int, Any], i: int, hs: Any, sig: bytes) -> None:
    """On the hashing thread, in order: the digest state before the signature, then it."""
    prefixes[i] = hs.copy()
    hs.update(sig)


def _same_layout(e: Checkpoint, order: list[TensorInfo]) -> bool:
    """Its tensors sit at the same offsets as the first edge's, so one in-order read of the
    tensors hashes the whole file (the signature, if any, last)."""
    if isinstance(e.file, DecodedFile):  # a compressed edge: its stored bytes are not these
        return False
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


def _check_counter_piece(name: str, parts: list[torch.Tensor], start: torch.Tensor,
                         room: list[int | None], edges: list[Checkpoint]) -> None:
    """An integer buffer (BatchNorm's ``num_batches_tracked``) counts training steps: an
    edge's may exceed the base's by at most the steps its vehicles report, and is never
    below zero (a counter of 2^62 was merged into every layer of the global before). An
    edge whose vehicles report no steps (another writer's) is not refused: its counter is
    taken as the base's (in ``parts``, after its bytes were hashed; BatchNorm with a
    momentum never reads a counter)."""
    base = start.long()
    for i, (e, p, extra) in enumerate(zip(edges, parts, room, strict=True)):
        if not p.numel():
            continue
        if int(p.min()) < 0:
            raise ClaimError(str(e.path), f"tensor {name!r}", f"counter {int(p.min())} is "
                             "negative")
        if extra is None:
            parts[i] = start.to(p.dtype)
            continue
        over = p.long() - base
        if int(over.max()) > extra:
            raise ClaimError(str(e.path), f"tensor {name!r}",
                             f"counter {int(p.long().max())} where the base has "
                             f"{int(base.max())} and the edge's vehicles report {extra} "
                             "training steps: a counter "
                             "grows by at most one a step")


def numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


@dataclass(frozen=True)
class _Piece:
    """Elements [lo, hi) of one model tensor across the edges, with their upward state."""

    info: TensorInfo
    item: int  # bytes an element
    lo: int
    hi: int
    last: bool  # the tensor's last piece
    parts: list[torch.Tensor]
    ups: list[dict[str, torch.Tensor]]
    start: torch.Tensor | None  # the base's piece, with --base
    base_state: dict[str, torch.Tensor]  # the cloud's state pieces the base carries
    lazy: _Lazy | None = None  # compressed edges' rows, decoded as added (``parts`` empty)
    squares: list[float] | None = None  # compressed edges' update norms, with their parts


@dataclass(frozen=True)
class _Lazy:
    """Compressed edges' values of one piece, an edge's row decoded only when it is added
    to the weighted mean, into one buffer (hot in cache for the sum that reads it)."""

    rows: RowsDecoder
    lo: int
    hi: int
    start: torch.Tensor
    out: torch.Tensor

    def value(self, i: int) -> tuple[torch.Tensor, float]:
        """Edge ``i``'s value (valid until the next call) and its update's squared norm."""
        sq = self.rows.row(i).value_and_norm_into(self.lo, self.hi, self.start, self.out)
        return self.out, sq


def _f32_piece(ck: Checkpoint, name: str, lo: int, hi: int) -> torch.Tensor:
    """Elements [lo, hi) of a float32 state tensor (addressed by element, whatever the
    dtype of the model tensor it belongs to)."""
    info = ck.file.by_name.get(name)
    if info is None or info.dtype != "F32":
        raise FedrcError(f"{ck.path}: lacks float32 state tensor {name!r}")
    return bytes_to_flat(ck.file.read_bytes(info, lo * 4, hi * 4), "F32")


def _aggregate_piece(strategy: Strategy, piece: _Piece, plan: Plan,
                     edges: list[Checkpoint], seen: SetMeasures, robust: RobustPlan | None,
                     workspace: Workspace) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One piece of one tensor across all edges: the cloud's aggregate in the stored dtype
    (in ``workspace``: valid until the next piece), and its new state pieces. Adds each
    edge's squared update norm to ``seen``; a robust rule scales, re-weighs or replaces
    the weighted mean (``robust``)."""
    if piece.lazy is not None or piece.squares is not None:
        return _aggregate_lazy(strategy, piece, plan, edges, seen, workspace)
    info = piece.info
    group = group_of(info.name, info.dtype in FLOATS)
    rule = robust.rule if robust is not None else None
    centering = rule if rule is not None and rule.coordinatewise and group is not None \
        else None  # the rule whose centre replaces the weighted mean
    node = NodeAggregation(strategy, "cloud", info.name, info.dtype in FLOATS,
                           centered=centering is not None, workspace=workspace)
    start = piece.start
    state = piece.base_state if node.param else {}
    norms_finite = seen.add(group, piece.parts, start)  # without a base: the values' own
    values = piece.parts if robust is None else [
        robust.value(group, i, p, start) for i, p in enumerate(piece.parts)]
    weights = plan.weights if robust is None else robust.weights
    for p, w, tau, up in zip(values, weights, plan.steps, piece.ups, strict=True):
        node.add(p, w, tau, up)
    center = None
    if centering is not None:
        # no weighted sum to check: finite norms mean finite values, else each is looked at
        if not norms_finite and not all(bool(torch.isfinite(p).all()) for p in values):
            _refuse_non_finite(info.name, edges)
        center = centering.center(values, torch.tensor(weights, dtype=torch.float64),
                                  workspace.ordering)
    elif not norms_finite and not node.sum_is_finite():
        # finite norms mean finite values, whose mean (the weights sum to one) is finite
        _refuse_non_finite(info.name, edges)
    fin = node.finish(start, state, {}, center)
    stored = workspace.borrow(2, fin.model.shape, piece.parts[0].dtype).copy_(fin.model)
    return stored, {key: fin.state[key] for key in plan.cloud_keys} if node.param else {}


def _aggregate_lazy(strategy: Strategy, piece: _Piece, plan: Plan, edges: list[Checkpoint],
                    seen: SetMeasures, workspace: Workspace
                    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``_aggregate_piece`` of a parameter's piece of compressed edges under the weighted
    mean, each edge's update norm measured from its decoded delta: rows decoded ahead
    (``piece.squares``), or each edge's row decoded, measured and added in turn
    (``piece.lazy``), top-k's mean at their kept positions alone, the base copied elsewhere
    (``WeightedMean.add_changed``: the dense sums' float32 mean bit for bit)."""
    info, lazy = piece.info, piece.lazy
    node = NodeAggregation(strategy, "cloud", info.name, True, workspace=workspace)
    changed = lazy.rows.changed(lazy.lo, lazy.hi, lazy.start) \
        if lazy is not None and node.plain_mean else None
    if piece.squares is not None:
        squares = piece.squares
        for p, w, tau, up in zip(piece.parts, plan.weights, plan.steps, piece.ups,
                                 strict=True):
            node.add(p, w, tau, up)
    elif lazy is not None and changed is not None and node.add_changed(  # top-k: changes
            torch.add(lazy.start, 0.0, out=lazy.out),  # the base: -0.0 + 0.0 is +0.0
            changed.at, changed.values, changed.column, plan.weights):
        squares = changed.squares
    else:
        assert lazy is not None
        squares = []
        for i, (w, tau, up) in enumerate(zip(plan.weights, plan.steps, piece.ups,
                                             strict=True)):
            value, sq = lazy.value(i)
            squares.append(sq)
            node.add(value, w, tau, up)
    if not seen.add_norms("parameters", squares, piece.start) and not node.sum_is_finite():
        _refuse_non_finite(info.name, edges)
    fin = node.finish(piece.start, piece.base_state, {}, None)
    stored = fin.model if fin.model.dtype == torch.float32 \
        else workspace.borrow(2, fin.model.shape, torch.float32).copy_(fin.model)
    return stored, {key: fin.state[key] for key in plan.cloud_keys}


def _refuse_non_finite(name: str, edges: list[Checkpoint]) -> None:
    """The weighted sum of tensor ``name`` is not finite: the child that holds a NaN or an
    infinity is named (the float64 sum of float32 values cannot overflow otherwise)."""
    for e in edges:
        t = e.read(name)
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise FedrcError(f"{e.path}: tensor {name!r} has non-finite values")
    raise FedrcError(f"tensor {name!r}: the weighted sum overflows")
