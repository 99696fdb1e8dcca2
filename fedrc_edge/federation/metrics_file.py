"""`--metrics-file` of `fedrc cloud run` and `fedrc edge run`: each step's state in the
Prometheus text exposition format (version 0.0.4), for the node exporter's textfile
collector that cron-driven jobs report through.

The format is written here rather than through ``prometheus_client`` because a file of a
few gauges needs none of that library's registries or servers, and the core install stays
without it; the tests parse what is written with ``prometheus_client``'s own parser.
Names follow Prometheus' conventions: a ``fedrc_`` prefix, base units in the name
(``_seconds``, ``_timestamp_seconds``), one gauge per quantity, labels for its parts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..cloud.runner import CloudAction
from ..edge.runner import EdgeAction
from ..files import storage
from ..formats.federation import (
    Layout,
    Manifest,
    current_round,
    read_record,
    read_round,
    round_bytes,
)


@dataclass(frozen=True)
class Gauge:
    """One metric: its name, help text, and its samples (labels, value)."""

    name: str
    help: str
    samples: Sequence[tuple[Mapping[str, str], float]] = field(default=())


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def exposition(gauges: Sequence[Gauge]) -> str:
    """The text format: ``# HELP``, ``# TYPE`` and one line a sample."""
    lines = []
    for g in gauges:
        lines += [f"# HELP {g.name} {g.help}", f"# TYPE {g.name} gauge"]
        for labels, value in g.samples:
            text = ",".join(f'{k}="{_escape(v)}"' for k, v in sorted(labels.items()))
            number = "NaN" if math.isnan(value) else repr(float(value))
            lines.append(f"{g.name}{{{text}}} {number}" if text else f"{g.name} {number}")
    return "\n".join(lines) + "\n"


def write_metrics(path: str | Path, gauges: Sequence[Gauge]) -> None:
    """Replace the metrics file atomically (a collector never reads half of it)."""
    storage.write_bytes(storage.location(path), exposition(gauges).encode(), force=True)


def cloud_gauges(fed: str | Path, manifest: Manifest, action: CloudAction, started: float,
                 ended: float) -> list[Gauge]:
    """What one cloud step leaves: the newest closed round, when it closed, its merged,
    refused and late edges, their weights, the new global's scores (overall and per city),
    the open round's contributions and foreign objects, and the step itself."""
    layout = Layout(storage.location(fed))
    base = {"federation": str(fed)}
    cur = current_round(layout, manifest)
    closed = read_round(layout, manifest, cur.round)
    record, _ = read_record(manifest, closed) if cur.round else (None, None)
    open_round = read_round(layout, manifest, cur.round + 1)
    rules = manifest.rules
    over = rules.rounds is not None and cur.round >= rules.rounds
    gauges = [
        Gauge("fedrc_round", "Newest closed round.", [(base, cur.round)]),
        Gauge("fedrc_round_closed_timestamp_seconds", "When the newest round closed (the "
              "cloud's clock).", [(base, cur.closed_at)]),
        Gauge("fedrc_federation_ended", "1 when the federation's last round has closed.",
              [(base, float(over))]),
        Gauge("fedrc_edges_pending", "Contributions in the open round.",
              [(base, 0.0 if over else float(len(open_round.contributions)))]),
        Gauge("fedrc_foreign_objects", "Objects of the open round the readers ignore.",
              [(base, float(len(open_round.ignored)))]),
        *_step(base, action.action, started, ended)]
    if cur.round:
        moved = round_bytes(closed)
        gauges += [Gauge("fedrc_round_bytes_up", "Bytes the edges' contributions to the newest "
                         "closed round weigh.", [(base, float(moved.up))]),
                   Gauge("fedrc_round_bytes_down", "Bytes an edge downloads of the newest "
                         "closed round's global (its delta when the cloud published one).",
                         [(base, float(moved.down_per_edge or 0))])]
    if record is not None:
        counts = {s: float(sum(e.status == s for e in record.edges))
                  for s in ("merged", "refused")}
        decided = {e.id for e in record.edges if e.status in counts}
        counts["late"] = float(sum(c.id not in decided for c in closed.contributions))
        gauges += [Gauge(f"fedrc_edges_{s}", f"Edges {s} in the newest closed round (late: "
                         "contributions there now that were neither merged nor refused).",
                         [(base, n)]) for s, n in counts.items()]
        gauges.append(Gauge("fedrc_edge_weight", "Each merged edge's cloud weight in the "
                            "newest closed round.", [({**base, "edge": e.id}, e.weight)
                                                    for e in record.edges
                                                    if e.status == "merged"
                                                    and e.weight is not None]))
        if record.metrics:
            gauges += _scores(base, record.metrics)
        gauges.append(Gauge("fedrc_round_eval_failed", "1 when the newest closed round's "
                            "evaluation failed (the round is recorded without metrics; the "
                            "next round's evaluation tries again).", [(
                                {**base, "kind": record.eval_error.kind}
                                if record.eval_error else base,
                                float(record.eval_error is not None))]))
    return gauges


def _scores(base: Mapping[str, str], metrics: Mapping[str, object]) -> list[Gauge]:
    """The newest global's mIoU and mF1 (paper and dataset definitions), overall
    (``group="all"``) and per city."""
    groups: dict[str, object] = {"all": metrics}
    found = metrics.get("groups")
    if isinstance(found, Mapping):
        groups.update(found)
    out = []
    for metric in ("mIoU", "mF1"):
        samples = []
        for group, doc in groups.items():
            if not isinstance(doc, Mapping):
                continue
            for definition in ("paper", "dataset"):
                part = doc.get(definition)
                value = part.get(metric) if isinstance(part, Mapping) else None
                if isinstance(value, int | float):
                    samples.append(({**base, "group": group, "definition": definition},
                                    float(value)))
        out.append(Gauge(f"fedrc_global_{metric.lower()}_percent", f"The newest global's "
                         f"{metric} in percent on the cloud's --eval-logs.", samples))
    return out


def edge_gauges(fed: str | Path, edge_id: str, action: EdgeAction, started: float,
                ended: float) -> list[Gauge]:
    """What one edge step leaves: the round it contributed to or waits on, and the step."""
    base = {"federation": str(fed), "edge": edge_id}
    return [Gauge("fedrc_round", "The round this edge contributed to or waits on.",
                  [(base, float(action.round))]),
            Gauge("fedrc_federation_ended", "1 when the federation's last round has closed.",
                  [(base, float(action.action == "federation-ended"))]),
            *_step(base, action.action, started, ended)]


def _step(base: Mapping[str, str], action: str, started: float, ended: float
          ) -> list[Gauge]:
    """The step itself: when it ended (with what it did) and how long it took."""
    return [Gauge("fedrc_last_step_timestamp_seconds", "When the runner's last step ended.",
                  [({**base, "action": action}, ended)]),
            Gauge("fedrc_step_duration_seconds", "How long the runner's last step took.",
                  [(base, ended - started)])]
