"""FedRC as a Flower strategy: the clients' arrays averaged with weights from their
Gaussians (the paper's Eqs. 9, 14, 15, in float64, the zero-distance rule of DESIGN §2),
through Flower's own Message API (flwr 1.42: ``flwr.serverapp.strategy.FedAvg``).

How FedRC's weights compose with Flower's server rules: FedAvgM and FedAdam (and every
Flower strategy built on FedAvg) take their average from ``FedAvg.aggregate_train`` by
``super()`` and then apply their server step. ``FedRCWeighting`` overrides that average,
so a class that lists the Flower strategy first and the mix-in after it,
``class FedRCAdam(FedAdam, FedRCWeighting)``, runs FedAdam's server step on FedRC's
average (Python's method order puts the mix-in between FedAdam and FedAvg). That is a
composition as fedrc's own (formats/strategies.md: the weighting chooses the average, the
server rule acts on it), and it needs no copy of Flower's code.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from logging import INFO, WARNING

import numpy as np
from flwr.app import Array, ArrayRecord, Message, MetricRecord
from flwr.serverapp.strategy import FedAdam, FedAvg, FedAvgM
from flwr.supercore import log

from ..maths.stats import Gaussian
from ..maths.weights import ChildWeights, child_weights

MEAN_KEY = "fedrc-mean"
VAR_KEY = "fedrc-var"


def fedrc_weighting(stats: list[tuple[int, float, float]]) -> ChildWeights:
    """The paper's weights of children with Gaussians (n, mean, var): the parent pooled
    by Eq. 9, each child's Bhattacharyya distance to it (Eq. 14), inverse-distance
    weights (Eq. 15)."""
    return child_weights([Gaussian(n, m, v) for n, m, v in stats])


def _claims(msg: Message, weight_key: str) -> tuple[int, float, float] | str:
    """A reply's (n, mean, var), or why it cannot be weighed."""
    metrics = next(iter(msg.content.metric_records.values()), None)
    if metrics is None:
        return "no MetricRecord"
    missing = [k for k in (weight_key, MEAN_KEY, VAR_KEY) if k not in metrics]
    if missing:
        return f"lacks {', '.join(missing)}"
    n, mean, var = metrics[weight_key], metrics[MEAN_KEY], metrics[VAR_KEY]
    if not (isinstance(n, int | float) and isinstance(mean, int | float)
            and isinstance(var, int | float)) or any(isinstance(x, bool) for x in (n, mean, var)):
        return f"{weight_key}, {MEAN_KEY} and {VAR_KEY} must be numbers"
    if not math.isfinite(n) or float(n) != int(n) or int(n) <= 0:
        return f"{weight_key} must be a positive integer, got {n!r}"
    if not (math.isfinite(mean) and math.isfinite(var)):
        return f"non-finite Gaussian ({mean!r}, {var!r})"
    if var <= 0:
        return f"{VAR_KEY} must be positive, got {var!r}"
    return int(n), float(mean), float(var)


class FedRCWeighting(FedAvg):
    """The mix-in: ``aggregate_train`` averages with FedRC's weights instead of the
    proportions. Replies whose statistics cannot be weighed are left out with a log line,
    as Flower leaves out replies that carry an error. ``children`` holds the last round's
    (n, mean, var) by node id, for ``write_edge_checkpoint``."""

    children: dict[int, dict[str, float | int]]

    def aggregate_train(self, server_round: int, replies: Iterable[Message]
                        ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        valid, _ = self._check_and_log_replies(list(replies), is_train=True)
        kept, stats = [], []
        for msg in valid:
            claim = _claims(msg, self.weighted_by_key)
            if isinstance(claim, str):
                log(WARNING, "FedRC: left out the reply of node %d: %s",
                    msg.metadata.src_node_id, claim)
                continue
            kept.append(msg)
            stats.append(claim)
        if not kept:
            return None, None
        cw = fedrc_weighting(stats)
        self.children = {int(m.metadata.src_node_id): {self.weighted_by_key: n, MEAN_KEY: mu,
                                                       VAR_KEY: var}
                         for m, (n, mu, var) in zip(kept, stats, strict=True)}
        arrays = _weighted_average([m.content for m in kept], cw.fedrc)
        metrics = self.train_metrics_aggr_fn([m.content for m in kept], self.weighted_by_key)
        # the parent's Gaussian pooled by Eq. 9, not an average of the children's moments
        metrics[self.weighted_by_key] = cw.parent.n
        metrics[MEAN_KEY], metrics[VAR_KEY] = cw.parent.mean, cw.parent.var
        metrics["fedrc-node-ids"] = [int(m.metadata.src_node_id) for m in kept]
        metrics["fedrc-weights"] = list(cw.fedrc)
        metrics["fedrc-proportions"] = list(cw.proportion)
        metrics["fedrc-distances"] = list(cw.distances)
        for m, w, p in zip(kept, cw.fedrc, cw.proportion, strict=True):
            log(INFO, "FedRC: node %d weight %.4f (proportion %.4f)",
                m.metadata.src_node_id, w, p)
        return arrays, metrics


def _weighted_average(contents: list, weights: list[float]) -> ArrayRecord:
    """Each array as sum_k w_k a_k in float64, cast back to its dtype."""
    total: dict[str, np.ndarray] = {}
    dtypes: dict[str, np.dtype] = {}
    for content, w in zip(contents, weights, strict=True):
        record = next(iter(content.array_records.values()))
        for key, value in record.items():
            a = value.numpy()
            dtypes.setdefault(key, a.dtype)
            part = a.astype(np.float64) * w
            total[key] = part if key not in total else total[key] + part
    return ArrayRecord({k: Array(np.asarray(v.astype(dtypes[k]))) for k, v in total.items()})


class FedRC(FedRCWeighting):
    """FedAvg with the paper's weights (each train reply's MetricRecord carries
    ``num-examples``, ``fedrc-mean``, ``fedrc-var``: ``gaussian_metrics``); FedAvg's
    constructor arguments."""


class FedRCAvgM(FedAvgM, FedRCWeighting):
    """FedAvgM's server momentum on FedRC's average."""


class FedRCAdam(FedAdam, FedRCWeighting):
    """FedAdam's server step on FedRC's average."""
