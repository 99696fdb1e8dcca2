"""The federated algorithms: the paper's eight (Table 2) and FedAdam, one class each.

`make_strategy` and `strategy_from_json` build one from a name (as chosen at `fedrc init`
and recorded in every checkpoint header); `ALGORITHMS` is the registry. A new algorithm is
a subclass of `Strategy` in its own module, registered here; nothing else changes.
"""

from __future__ import annotations

from collections.abc import Mapping

from ..errors import FedrcError, UsageError
from .base import (
    STATE_PREFIX,
    BufferAggregate,
    Child,
    ClientContext,
    ClientHooks,
    ClientOutput,
    Finished,
    Param,
    Strategy,
    Tier,
    WeightedMean,
    is_buffer,
    is_parameter,
    state_name,
)
from .fedadam import FedAdam
from .fedavg import FedAvg
from .fedavgm import FedAvgM
from .feddyn import FedDyn
from .fedir import FedIR
from .fednova import FedNova
from .fedprox import FedProx
from .fedrc import FedRC
from .scaffold import Scaffold

ALGORITHMS: dict[str, type[Strategy]] = {
    cls.name: cls
    for cls in (FedAvg, FedRC, FedProx, FedDyn, FedAvgM, FedIR, FedNova, Scaffold, FedAdam)
}

__all__ = [
    "ALGORITHMS", "STATE_PREFIX", "BufferAggregate", "Child",
    "ClientContext", "ClientHooks", "ClientOutput", "Finished", "Param", "Strategy", "Tier",
    "WeightedMean", "algorithm", "is_buffer", "is_parameter", "make_strategy", "state_name",
    "strategy_from_json",
]


def algorithm(name: str) -> type[Strategy]:
    """The class of algorithm ``name``; a clear error naming the known ones otherwise."""
    cls = ALGORITHMS.get(name)
    if cls is None:
        raise UsageError(f"unknown strategy {name!r}; choose one of {', '.join(ALGORITHMS)}")
    return cls


def make_strategy(name: str, weighting: str | None = None,
                  params: Mapping[str, object] | None = None, tiers: str | None = None
                  ) -> Strategy:
    """An algorithm by name (see `fedrc strategies`), with its default weighting, tiers and
    parameters unless given; parameters it does not take, or out of range, are refused."""
    return algorithm(name)(weighting, params, tiers)


def strategy_from_json(obj: Mapping[str, object], where: str = "strategy") -> Strategy:
    """The strategy a checkpoint header records (bad values are the file's fault: exit 3)."""
    try:
        params = {k: v for k, v in obj.items() if k not in ("name", "weighting", "tiers")}
        weighting, tiers = obj.get("weighting"), obj.get("tiers")
        return make_strategy(str(obj.get("name")),
                             weighting if isinstance(weighting, str) else None, params,
                             tiers if isinstance(tiers, str) else None)
    except UsageError as exc:
        raise FedrcError(f"{where}: {exc}") from exc
