"""What the cloud checks before an edge's claims weigh (formats/checkpoint.md §8). Pure.

FedRC's weights come from statistics the edge reports. Without the data nothing can prove
them, but much can be refuted: the edge's Gaussian must be the pooling (Eqs. 8-9) of the
vehicles it lists, every n must be the frames its files yielded, every mean and variance
must be possible for 8-bit pixels, the tensors must be the model the header names, and the
update must not dwarf the other edges' updates. A signed, consistent, plausible lie still
passes; the docs say so.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from ..errors import ClaimError, FedrcError
from ..formats.header import GaussianRecord, Header, StrategyRecord
from ..maths.stats import Gaussian, pool
from ..strategies.robust import yardstick

REL_TOL = 1e-9
PIXEL_MAX = 255.0
# The largest unbiased variance of L >= 3 values in [0, 255] (L = 3WH >= 3): 255^2/3 at L = 3
# or 4, falling towards 255^2/4 as L grows. A node of n images has delta^2 <= this / n.
IMAGE_VAR_MAX = PIXEL_MAX * PIXEL_MAX / 3.0
# A labelled frame is two MCAP message records (31 bytes of framing each) with an image and
# a mask inside: no log holds more frames than its bytes / 64.
MIN_FRAME_BYTES = 64


def check_gaussian(where: str, name: str, g: GaussianRecord) -> Gaussian:
    """A reported (n, mean, var) that 8-bit images could give."""
    n, mean, var = g.n, g.mean, g.var
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ClaimError(where, f"{name}.n", f"must be a positive integer, got {n!r}")
    for key, value in (("mean", mean), ("var", var)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise ClaimError(where, f"{name}.{key}", f"must be a finite number, got {value!r}")
    if not 0.0 <= mean <= PIXEL_MAX:
        raise ClaimError(where, f"{name}.mean", f"{mean} is outside [0, 255]")
    if not 0.0 < var <= IMAGE_VAR_MAX / n:
        raise ClaimError(where, f"{name}.var", f"{var} is impossible for {n} 8-bit images "
                         f"(must be in (0, {IMAGE_VAR_MAX / n:.6g}])")
    return Gaussian(int(n), float(mean), float(var))


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=REL_TOL, abs_tol=0.0) or a == b


def check_edge_claims(where: str, header: Header) -> Gaussian:
    """An edge header's statistics against its own children; returns its Gaussian."""
    if header.stats is None:
        raise ClaimError(where, "stats", "an edge checkpoint must report its Gaussian")
    edge = check_gaussian(where, "stats", header.stats)
    children = header.children
    if not children:
        raise ClaimError(where, "children", "an edge checkpoint must list its vehicles")
    kids = []
    seen: set[str] = set()
    for i, c in enumerate(children):
        name = f"children[{i}]"
        if c.kind != "vehicle":
            raise ClaimError(where, f"{name}.kind", f"an edge's children are vehicles, "
                             f"not {c.kind!r}")
        if c.id in seen:
            raise ClaimError(where, f"{name}.id", f"vehicle {c.id!r} is listed twice")
        seen.add(c.id)
        g = check_gaussian(where, name, c.gaussian)
        frames = c.frames  # optional for other writers (formats/checkpoint.md §3)
        if frames is not None and frames != g.n:
            raise ClaimError(where, f"{name}.frames", f"{frames!r} frames trained, but n = "
                             f"{g.n}")
        files = c.files
        if files is not None:
            if sum(f.frames for f in files) != g.n:
                raise ClaimError(where, f"{name}.files", f"its files yielded "
                                 f"{sum(f.frames for f in files)} frames, but n = {g.n}")
            for j, f in enumerate(files):
                if f.frames * MIN_FRAME_BYTES > f.bytes:
                    raise ClaimError(where, f"{name}.files[{j}].frames",
                                     f"{f.frames} frames cannot fit in a log of "
                                     f"{f.bytes} bytes")
        kids.append(g)
    pooled = pool(kids)
    if pooled.n != edge.n:
        raise ClaimError(where, "stats.n", f"{edge.n} is not the sum of its vehicles' n "
                         f"({pooled.n})")
    if not _close(pooled.mean, edge.mean):
        raise ClaimError(where, "stats.mean", f"{edge.mean!r} is not the pooling of its "
                         f"vehicles (Eq. 8 gives {pooled.mean!r})")
    if not _close(pooled.var, edge.var):
        raise ClaimError(where, "stats.var", f"{edge.var!r} is not the pooling of its "
                         f"vehicles (Eq. 8 gives {pooled.var!r})")
    return edge


def check_base_rules(where: str, child: StrategyRecord, base: StrategyRecord, base_name: str
                     ) -> None:
    """A child trains by its base's rules: a strategy record that differs from the base's
    in any field (name, weighting, tiers, any parameter, ``max_weight`` included) is
    refused, naming the field, whatever the number of children (issue 47: one edge alone
    could drop the bound it was given)."""
    diff = child.first_difference(base)
    if diff is None:
        return
    key, mine, theirs = diff

    def said(v: object) -> str:
        return "absent" if v is None else repr(v)

    raise ClaimError(where, f"strategy.{key}", f"{said(mine)}, where its base ({base_name}) "
                     f"has {said(theirs)}: a child is merged by its base's rules")


def check_disjoint_logs(edges: Sequence[tuple[str, Header]]) -> None:
    """No log (by sha256) is claimed by two edges: the same drives under two edge ids
    would count twice."""
    owner: dict[str, str] = {}
    for where, header in edges:
        for c in header.children:
            for f in c.files or ():
                first = owner.setdefault(f.sha256, where)
                if first != where:
                    raise ClaimError(where, "children.files", f"log {f.path} (sha256 "
                                     f"{f.sha256[:12]}...) was also trained on by {first}; "
                                     "pass --allow-shared-logs if that is meant")


@dataclass
class GroupScreen:
    """One group of tensors (``parameters``, ``running_mean``, ``running_var``) screened
    across the edges: each edge's norm, the yardstick and each edge's ratio to it."""

    norms: dict[str, float]
    yardstick: float
    ratios: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        return {"norms": self.norms, "yardstick": self.yardstick, "ratios": self.ratios}


@dataclass
class Screening:
    """The norm screen over one merge: per group of tensors, ‖edge − base‖ (``measure``
    "update") or, without a base, ‖edge‖ ("parameters"), each against the group's yardstick:
    the lower median of all the edges' norms, never below the group's floor."""

    ratio_limit: float
    groups: dict[str, GroupScreen]
    measure: str = "update"
    outliers: list[str] = field(default_factory=list)
    reasons: dict[str, tuple[str, float]] = field(default_factory=dict)  # edge: worst group

    @property
    def norms(self) -> dict[str, float]:
        """The parameters' norms (the update norms of the record)."""
        return self.groups["parameters"].norms if "parameters" in self.groups else {}

    @property
    def ratios(self) -> dict[str, float]:
        return self.groups["parameters"].ratios if "parameters" in self.groups else {}


def _ratio(norm: float, yardstick: float) -> float:
    if yardstick > 0:
        ratio = norm / yardstick
    else:
        ratio = math.inf if norm > 0 else 1.0
    return ratio if math.isfinite(ratio) else 1e308


def screen_updates(norms: Mapping[str, Mapping[str, float]], ratio_limit: float,
                   floors: Mapping[str, float] | None = None,
                   measure: str = "update") -> Screening:
    """Flag every edge whose norm in some group exceeds ``ratio_limit`` times that group's
    yardstick: the lower median of all the edges' norms (edges inflating theirs cannot raise
    it while they are at most half the set, as they could "the median of the others", which
    counts a colluder's partner), and at least the group's floor (edges sending nothing
    cannot lower it to zero and make an honest edge the outlier). One edge alone has nothing
    to be compared with and is never flagged."""
    if not ratio_limit > 0:
        raise FedrcError(f"--max-update-ratio must be positive, got {ratio_limit}")
    out = Screening(ratio_limit, {}, measure)
    for group, by_edge in norms.items():
        values = list(by_edge.values())
        gs = GroupScreen(dict(by_edge), yardstick(values, (floors or {}).get(group, 0.0)))
        out.groups[group] = gs
        if len(values) < 2:
            continue
        for ident, norm in by_edge.items():
            ratio = gs.ratios[ident] = _ratio(norm, gs.yardstick)
            if ratio > ratio_limit and ratio > out.reasons.get(ident, ("", 0.0))[1]:
                out.reasons[ident] = (group, ratio)
    out.outliers = [i for i in next(iter(norms.values()), {}) if i in out.reasons]
    return out
