"""Edges that lie, for robustness experiments (`fedrc simulate`'s ``attack``): an edge's
honest checkpoint rewritten with its parameter update scaled (``scale``: w = g + k (w - g))
or reversed (``flip``: w = g - (w - g)), from a given round on. BatchNorm statistics and
the header are left as the edge wrote them, as a model-poisoning edge would."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import FedrcError
from ..formats.checkpoint import load_all, write_checkpoint
from ..maths.option_values import integer, number
from ..strategies import is_parameter

KINDS = ("scale", "flip")


@dataclass(frozen=True)
class Attack:
    """Which edges lie, how, and from which round."""

    edges: tuple[str, ...]
    kind: str = "scale"
    factor: float = 1000.0
    from_round: int = 1

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise FedrcError(f"attack kind {self.kind!r}: choose one of {', '.join(KINDS)}")
        number("attack factor", self.factor)
        integer("attack from_round", self.from_round, 1)

    @staticmethod
    def from_json(obj: Mapping[str, Any]) -> Attack:
        return Attack(tuple(str(e) for e in obj["edges"]), str(obj.get("kind", "scale")),
                      float(obj.get("factor", 1000.0)), int(obj.get("from_round", 1)))

    def to_json(self) -> dict[str, object]:
        return {"edges": list(self.edges), "kind": self.kind, "factor": self.factor,
                "from_round": self.from_round}

    def applies(self, edge_id: str, rnd: int) -> bool:
        return edge_id in self.edges and rnd >= self.from_round

    def apply(self, edge: Path, base: Path) -> None:
        """Rewrite ``edge`` (trained from ``base``) with its update scaled or reversed."""
        header, tensors = load_all(edge)
        _, start = load_all(base)
        k = self.factor if self.kind == "scale" else -1.0
        for name, t in tensors.items():
            if is_parameter(name, t.is_floating_point()) and name in start:
                g = start[name].double()
                tensors[name] = (g + k * (t.double() - g)).to(t.dtype)
        write_checkpoint(edge, header.to_json(), tensors, force=True)
