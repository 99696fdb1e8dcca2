"""A federation's rules (the manifest's ``rules``, formats/federation.md): how rounds close
and what the cloud's merge checks, fixed at ``fedrc cloud start``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NotRequired, TypedDict

from .header import CodecRecord


class RulesDoc(TypedDict):
    """The manifest's ``rules`` (formats/federation.md)."""

    quorum: int
    min_edges: int
    deadline_s: float | None
    rounds: int | None
    max_update_ratio: float
    drop_outliers: bool
    max_weight: float | None
    max_contributions: int
    robust: NotRequired[dict[str, object]]
    codec: NotRequired[dict[str, object]]


@dataclass(frozen=True)
class Rules:
    """How rounds close and what the cloud's merge checks (``fedrc cloud start``)."""

    quorum: int
    min_edges: int = 1
    deadline_s: float | None = None  # after the previous round closed, on the cloud's clock
    rounds: int | None = None  # the federation ends after this round
    max_update_ratio: float = 10.0
    drop_outliers: bool = False
    max_weight: float | None = None
    robust: Mapping[str, Any] | None = None  # the merge's robust rule: {"rule": ..., params}
    max_contributions: int = 64  # contributions a round looks at (default: the roster's edges)
    codec: Mapping[str, Any] | None = None  # the updates' codec {"name", "params"}: None, none

    def to_json(self) -> RulesDoc:
        out = RulesDoc(
            quorum=self.quorum, min_edges=self.min_edges, deadline_s=self.deadline_s,
            rounds=self.rounds, max_update_ratio=self.max_update_ratio,
            drop_outliers=self.drop_outliers, max_weight=self.max_weight,
            max_contributions=self.max_contributions)
        if self.robust is not None:
            out["robust"] = dict(self.robust)
        if self.codec is not None:
            out["codec"] = dict(self.codec)
        return out

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> Rules:
        robust = obj.get("robust")  # optional: manifests before robust rules have none
        codec = obj.get("codec")  # optional: manifests before codecs have none
        return cls(int(obj["quorum"]), int(obj["min_edges"]), opt_float(obj["deadline_s"]),
                   None if obj["rounds"] is None else int(obj["rounds"]),
                   float(obj["max_update_ratio"]), bool(obj["drop_outliers"]),
                   opt_float(obj["max_weight"]),
                   dict(robust) if isinstance(robust, Mapping) else None,
                   int(obj["max_contributions"]),
                   dict(codec) if isinstance(codec, Mapping) else None)

    @property
    def codec_record(self) -> CodecRecord | None:
        """The federation's codec (None: ``none``, every update stored whole)."""
        if self.codec is None or self.codec.get("name") in (None, "none"):
            return None
        return CodecRecord.from_json(self.codec)


def opt_float(value: Any) -> float | None:
    return None if value is None else float(value)
