"""FedAvg (McMahan et al. 2017): the weighted mean of the children, proportion weights."""

from __future__ import annotations

from .base import Strategy


class FedAvg(Strategy):
    name = "fedavg"
    summary = "FedAvg: average of the children by dataset size"
    reference = "McMahan et al., AISTATS 2017"
