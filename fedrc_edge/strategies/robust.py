"""Robust aggregation rules, composed with any weighting and any strategy (pure math).

A node (an edge over its vehicles, the cloud over its edges) aggregates with its strategy's
rule over the weighted sum Σ p_k w_k. A robust rule changes what goes into that sum, so that
f lying children cannot move it far, and leaves the strategy's rule to act on the result
(formats/strategies.md, "Robust rules"):

- ``clip`` (Sun et al. 2019, "Can you really backdoor federated learning?", norm
  thresholding): each child's update u_k = w_k - w_start is scaled to at most K times the
  lower median update norm of the set (all children, by count: a scale that up to n/2
  liars inflating theirs cannot raise, never below a floor that liars sending nothing
  cannot lower), then weighted as usual. Each group of tensors (parameters, BatchNorm running means,
  running variances) has its own norms and its own median.
- ``median`` (Yin et al. 2018, coordinate-wise median): per coordinate, the weighted median
  of the children's values (the value where the cumulative weight reaches one half; with
  uniform weights the ordinary median, as Flower's ``aggregate_median``). It holds while
  the liars' weight is under one half: with claimed weights, cap them (``--max-weight``).
- ``trimmed-mean`` (Yin et al. 2018, coordinate-wise trimmed mean, β): per coordinate, the
  ⌊βn⌋ largest and ⌊βn⌋ smallest values are dropped by count (as Flower's
  ``aggregate_trimmed_avg``), whatever weights they claim, and the rest are averaged with
  their weights, renormalised. It holds against up to ⌊βn⌋ liars.
- ``multi-krum`` (Blanchard et al. 2017, f, m): each child's score is the sum of its squared
  distances to its n - f - 2 nearest others (over the parameters); the m best-scored
  children are kept and averaged with their weights, renormalised (with proportion weights,
  Flower's ``aggregate_krum``). The guarantee needs n > 2f + 2.

Clip and Multi-Krum need measures of the whole set first (norms, pairwise distances: a pass
over every child's parameters); median and trimmed mean act on one piece of one tensor at a
time but need every child's piece at once (n values a coordinate, sorted).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

from ..errors import FedrcError, UsageError
from ..maths.option_values import integer, number
from .base import is_buffer, is_parameter
from .ordering import Ranks, Scratch, at_rank, column_map
from .workspace import Workspace

if TYPE_CHECKING:
    import torch

    from .ordering import Rows

TIE_TOL = 1e-12  # cumulative weights this close to one half are a tie (averaged)


def group_of(name: str, floating: bool) -> str | None:
    """The group whose norms a tensor's update adds to: ``parameters``, ``running_mean``
    or ``running_var``; None for counters (never scaled; the maximum is taken)."""
    if is_parameter(name, floating):
        return "parameters"
    if floating and is_buffer(name):
        return name.rsplit(".", 1)[-1]
    return None


def yardstick(norms: Sequence[float], floor: float = 0.0) -> float:
    """A set's typical update norm: the lower median of all its norms (liars who inflate
    theirs cannot raise it while they are at most half the set), never below ``floor`` (so
    that liars who send nothing cannot lower it to zero). The screen and clip share it."""
    return max(statistics.median_low(norms), floor) if norms else floor


@dataclass
class SetMeasures:
    """What the set-level rules need, summed over every piece of every tensor: each child's
    squared update norm per group and (Multi-Krum) the pairwise squared distances of the
    children's parameters."""

    children: int
    distances: bool = False
    norms: dict[str, list[float]] = field(default_factory=dict)
    pairwise: list[list[float]] | None = None
    floors: dict[str, float] = field(default_factory=dict)  # the smallest yardstick a group has
    base: dict[str, float] = field(default_factory=dict)  # squared norm of the start, by group
    _room: Workspace = field(default_factory=Workspace, repr=False, compare=False)

    def add(self, group: str | None, parts: Sequence[torch.Tensor],
            start: torch.Tensor | None) -> bool:
        """One piece of one tensor across the children (and the piece they started from).
        Returns whether every child's squared norm of the piece is finite (if one is not,
        its values may hold a NaN or an infinity, or only overflow the dot product)."""
        import torch

        if group is None:
            return True
        # in the stored dtype: a screen or a clip bound needs no float64 sums, and the
        # widening copy doubled the cost of merging (never in place: the parts are hashed)
        sq = self.norms.setdefault(group, [0.0] * self.children)
        keep = self.distances and group == "parameters"
        diffs = []
        finite = True
        for i, p in enumerate(parts):
            d = p if start is None else self._diff(p, start, fresh=keep)
            d = d if d.dtype in (torch.float32, torch.float64) else d.float()
            norm = float(torch.dot(d, d))
            finite = finite and math.isfinite(norm)
            sq[i] += norm
            diffs.append(d)
        self._add_base(group, start)
        if self.distances and group == "parameters":
            if self.pairwise is None:
                self.pairwise = [[0.0] * self.children for _ in range(self.children)]
            rows = torch.stack([d.double() for d in diffs])
            dist = torch.cdist(rows, rows).square().tolist()  # direct differences, n <= 25
            for i in range(self.children):
                for j in range(self.children):
                    self.pairwise[i][j] += dist[i][j]
        return finite

    def add_norms(self, group: str, squares: Sequence[float], start: torch.Tensor | None
                  ) -> bool:
        """One piece of one tensor across the children, as ``add`` but from each child's
        squared update norm of the piece measured already (a compressed edge's, from its
        decoded delta); returns whether every one is finite."""
        sq = self.norms.setdefault(group, [0.0] * self.children)
        for i, x in enumerate(squares):
            sq[i] += x
        self._add_base(group, start)
        return all(math.isfinite(x) for x in squares)

    def _add_base(self, group: str, start: torch.Tensor | None) -> None:
        """The squared norm of the piece the children started from, to the group's."""
        import torch

        if start is not None:
            s = start if start.dtype in (torch.float32, torch.float64) else start.float()
            self.base[group] = self.base.get(group, 0.0) + float(torch.dot(s, s))

    def _diff(self, p: torch.Tensor, start: torch.Tensor, fresh: bool) -> torch.Tensor:
        """p - start, into a buffer reused across pieces (a fresh one when kept)."""
        import torch

        if fresh:
            return torch.sub(p, start)
        return torch.sub(p, start, out=self._room.borrow(0, p.shape, p.dtype))

    def set_floors(self, min_update_scale: float) -> None:
        """Each group's floor: ``min_update_scale`` times the norm of what the children
        started from (an update that small is no yardstick for the others)."""
        self.floors = {g: min_update_scale * math.sqrt(v) for g, v in self.base.items()}

    def norm(self, group: str) -> list[float]:
        return [math.sqrt(v) for v in self.norms.get(group, [0.0] * self.children)]

    def yardstick(self, group: str) -> float:
        """The group's typical update norm (``yardstick``)."""
        return yardstick(self.norm(group), self.floors.get(group, 0.0))

    def keep(self, kept: Sequence[int]) -> SetMeasures:
        """The measures of the children ``kept`` only (after a screen left some out): no
        second read of the edges."""
        out = SetMeasures(len(kept), self.distances, floors=dict(self.floors),
                          base=dict(self.base))
        out.norms = {g: [v[i] for i in kept] for g, v in self.norms.items()}
        if self.pairwise is not None:
            out.pairwise = [[self.pairwise[i][j] for j in kept] for i in kept]
        return out


@dataclass(frozen=True)
class RobustPlan:
    """A rule's decisions for one aggregation: per child, the factor its update is scaled
    by in each group (clip), and the weights (Multi-Krum's renormalised over the kept)."""

    weights: list[float]
    scales: dict[str, list[float]] = field(default_factory=dict)
    kept: list[int] | None = None
    record: dict[str, object] = field(default_factory=dict)
    rule: RobustRule | None = None  # a coordinate-wise rule's centre replaces the mean

    def value(self, group: str | None, i: int, part: torch.Tensor,
              start: torch.Tensor | None) -> torch.Tensor:
        """Child ``i``'s piece as the aggregation sees it (its update scaled back)."""
        scale = self.scales.get(group or "", None)
        if scale is None or scale[i] == 1.0:
            return part
        assert start is not None  # clip needs the start (checked when the rule is chosen)
        return start.double() + (part.double() - start.double()) * scale[i]


class RobustRule:
    """One robust rule with its parameter values (subclasses: one per rule)."""

    name: ClassVar[str]
    options: ClassVar[tuple[str, ...]] = ()  # its parameters, as option files name them
    needs_start: ClassVar[bool] = False  # measures updates, so needs the model started from
    needs_distances: ClassVar[bool] = False
    coordinatewise: ClassVar[bool] = False  # replaces the weighted mean per coordinate

    def plan(self, measures: SetMeasures, weights: Sequence[float],
             ids: Sequence[str]) -> RobustPlan:
        """The rule's decisions from the whole set's measures."""
        return RobustPlan(list(weights), record=self.to_json(), rule=self)

    def center(self, values: Rows, weights: torch.Tensor, scratch: Scratch | None = None
               ) -> torch.Tensor:
        """Per coordinate (column) of ``values`` (a row of elements a child: equal-length
        tensors, or one children x elements tensor), the rule's value: here the weighted
        mean (a rule that is not coordinate-wise changes the children's values or weights
        instead). ``scratch``: the ordering's arrays, lent by a caller that calls again
        (the value is then valid until its next call)."""
        import torch

        w = weights.double()
        return (torch.stack([v.double() for v in values]) * w[:, None]).sum(dim=0) / w.sum()

    def to_json(self) -> dict[str, object]:
        return {"rule": self.name}

    def check_children(self, n: int) -> list[str]:
        """Refuses a set the rule cannot act on; returns warnings for one it acts on
        without its guarantee."""
        return []


class Clip(RobustRule):
    name = "clip"
    options = ("clip_factor",)
    needs_start = True

    def __init__(self, clip_factor: object = 2.0) -> None:
        self.factor = number("--clip-factor", clip_factor, 0.0, low_open=True)

    def plan(self, measures: SetMeasures, weights: Sequence[float],
             ids: Sequence[str]) -> RobustPlan:
        scales: dict[str, list[float]] = {}
        bounds: dict[str, float] = {}
        for group in measures.norms:
            norms = measures.norm(group)
            bound = self.factor * measures.yardstick(group)
            bounds[group] = bound
            scales[group] = [1.0 if n <= bound else bound / n for n in norms]
        record = {**self.to_json(), "bounds": bounds,
                  "scales": {g: dict(zip(ids, s, strict=True)) for g, s in scales.items()}}
        return RobustPlan(list(weights), scales, record=record, rule=self)

    def to_json(self) -> dict[str, object]:
        return {"rule": self.name, "clip_factor": self.factor}


def weighted_median(values: Rows, weights: torch.Tensor, scratch: Scratch | None = None
                    ) -> torch.Tensor:
    """Per column of ``values`` (a row a child), the smallest value whose cumulative
    weight reaches half the total; on an exact tie (the cumulative weight is one half), the
    mean of it and the next value. Cumulative weights are summed in rank order."""
    import numpy as np
    import torch

    n = len(values)
    w = weights.double().numpy()
    half = float(weights.double().sum()) / 2
    reach, tol = half - TIE_TOL * 2 * half, TIE_TOL * 2 * half

    def median(ranks: Ranks) -> np.ndarray:
        cum = ranks.weights(w)  # in place: rank r's weight over ranks 0..r
        first = np.less(cum[0], reach).astype(np.int16)
        for r in range(1, n):
            np.add(cum[r - 1], cum[r], out=cum[r])
            first += np.less(cum[r], reach)
        # cum never decreases along the ranks, so the first rank that reaches the
        # threshold is the number of ranks below it (none reach it: rank 0)
        first[first == n] = 0
        low = ranks.pick(first)
        tie = np.abs(at_rank(cum, first) - half) <= tol
        if tie.any():
            low = np.where(tie, (low + ranks.pick(np.minimum(first + 1, n - 1))) / 2, low)
        return low

    return torch.from_numpy(column_map(values, median, scratch=scratch))


class Median(RobustRule):
    name = "median"
    coordinatewise = True

    def center(self, values: Rows, weights: torch.Tensor, scratch: Scratch | None = None
               ) -> torch.Tensor:
        return weighted_median(values, weights, scratch)


class TrimmedMean(RobustRule):
    name = "trimmed-mean"
    options = ("trim_beta",)
    coordinatewise = True

    def __init__(self, trim_beta: object = 0.25) -> None:
        self.beta = number("--trim-beta", trim_beta, 0.0, 0.5)
        if self.beta >= 0.5:
            raise UsageError(f"--trim-beta must be below 0.5, got {trim_beta!r}")

    def cut(self, n: int) -> int:
        return int(self.beta * n)

    def check_children(self, n: int) -> list[str]:
        if self.cut(n) == 0:
            return [f"trimmed-mean: beta {self.beta:g} trims no value of {n} children "
                    f"(floor(beta n) = 0): it is the weighted mean"]
        return []

    def center(self, values: Rows, weights: torch.Tensor, scratch: Scratch | None = None
               ) -> torch.Tensor:
        """The kept ranks summed in rank order."""
        import numpy as np
        import torch

        n = len(values)
        k = self.cut(n)
        w = weights.double().numpy()

        def trimmed(ranks: Ranks) -> np.ndarray:
            kept = ranks.values(k, n - k)
            kw = ranks.weights(w, k, n - k)
            total, wsum, plain = kw[0].copy(), kept[0] * kw[0], kept[0].copy()
            for r in range(1, n - 2 * k):
                total += kw[r]
                wsum += kept[r] * kw[r]
                plain += kept[r]
            # every kept weight 0 (children of weight 0): the kept values' plain mean
            return np.where(total > 0, wsum / np.where(total > 0, total, 1.0),
                            plain / (n - 2 * k))

        return torch.from_numpy(column_map(values, trimmed, scratch=scratch))

    def to_json(self) -> dict[str, object]:
        return {"rule": self.name, "trim_beta": self.beta}


class MultiKrum(RobustRule):
    name = "multi-krum"
    options = ("krum_f", "krum_m")
    needs_distances = True

    def __init__(self, krum_f: object = 1, krum_m: object = 0) -> None:
        self.f = integer("--krum-f", krum_f, 0)
        self.m = integer("--krum-m", krum_m, 0)

    def keep(self, n: int) -> int:
        return self.m if self.m else n - self.f

    def check_children(self, n: int) -> list[str]:
        if n < self.f + 3 or not 1 <= self.keep(n) <= n:
            raise FedrcError(f"multi-krum with f = {self.f}, m = {self.keep(n)} needs at least "
                             f"f + 3 = {self.f + 3} children and 1 <= m <= n; got {n}")
        if n <= 2 * self.f + 2:
            return [f"multi-krum: {n} children, f = {self.f}: Blanchard et al.'s guarantee "
                    f"needs n > 2f + 2 = {2 * self.f + 2}"]
        return []

    def scores(self, pairwise: Sequence[Sequence[float]]) -> list[float]:
        """Each child's sum of squared distances to its n - f - 2 nearest others."""
        n = len(pairwise)
        near = n - self.f - 2
        return [math.fsum(sorted(pairwise[i][j] for j in range(n) if j != i)[:near])
                for i in range(n)]

    def plan(self, measures: SetMeasures, weights: Sequence[float],
             ids: Sequence[str]) -> RobustPlan:
        assert measures.pairwise is not None
        scores = self.scores(measures.pairwise)
        m = self.keep(len(scores))
        kept = sorted(sorted(range(len(scores)), key=lambda i: (scores[i], i))[:m])
        total = math.fsum(weights[i] for i in kept)
        new = [(weights[i] / total if total > 0 else 1.0 / m) if i in kept else 0.0
               for i in range(len(weights))]
        record = {**self.to_json(), "scores": dict(zip(ids, scores, strict=True)),
                  "kept": [ids[i] for i in kept]}
        return RobustPlan(new, kept=kept, record=record, rule=self)

    def to_json(self) -> dict[str, object]:
        return {"rule": self.name, "krum_f": self.f, "krum_m": self.m}


RULES: dict[str, type[RobustRule]] = {c.name: c for c in (Clip, Median, TrimmedMean,
                                                           MultiKrum)}


def make_robust(name: str | None, params: Mapping[str, object] | None = None
                ) -> RobustRule | None:
    """A robust rule by name (None: the plain weighted mean) with its parameters
    (``Rule.options``; None: the default). Bad names and values are wrong use."""
    if name is None:
        return None
    if name not in RULES:
        raise UsageError(f"unknown robust rule {name!r}; choose one of {', '.join(RULES)}")
    rule = RULES[name]
    given = {k: v for k, v in (params or {}).items() if v is not None}
    extra = sorted(set(given) - set(rule.options))
    if extra:
        raise UsageError(f"robust rule {name} takes no " + ", ".join(
            "--" + k.replace("_", "-") for k in extra))
    return rule(**given)  # each constructor checks its values


def robust_from_json(obj: Mapping[str, object]) -> RobustRule | None:
    """The rule a header or an option file records (``{"rule": ..., params}``)."""
    rule = obj.get("rule")
    return make_robust(str(rule) if rule is not None else None,
                       {k: v for k, v in obj.items() if k != "rule"})
