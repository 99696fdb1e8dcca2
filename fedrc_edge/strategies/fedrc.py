"""FedRC (IROS 2024): the weighted mean with inverse-Bhattacharyya weights (Eq. 15)."""

from __future__ import annotations

from .base import Strategy


class FedRC(Strategy):
    name = "fedrc"
    summary = "FedRC: average with Bhattacharyya-distance weights"
    reference = "FedRC, IROS 2024 (Eqs. 6-9, 14, 15)"
    default_weighting = "fedrc"
