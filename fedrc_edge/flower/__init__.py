"""FedRC for Flower users (the ``flower`` extra: ``pip install 'fedrc-edge[flower]'``).

- ``FedRC``: a Flower strategy (a ``flwr.serverapp.strategy.FedAvg``) that averages the
  clients' arrays with the paper's weights (Eqs. 9, 14, 15) from the Gaussian each client
  reports; ``FedRCAvgM`` and ``FedRCAdam`` put the same weights under Flower's server
  optimizers, and any Flower strategy built on FedAvg gets them by the same mix-in.
- ``gaussian_metrics``: a client's (n, mean, var) from its images, by the same exact sums
  as ``fedrc stats``.
- ``write_edge_checkpoint``: the result of a city's Flower rounds as a fedrc edge
  checkpoint, which ``fedrc merge`` and ``fedrc cloud run`` take beside ingest-made edges.
"""

from __future__ import annotations

from .client import gaussian_metrics
from .edge import write_edge_checkpoint
from .strategy import MEAN_KEY, VAR_KEY, FedRC, FedRCAdam, FedRCAvgM, fedrc_weighting

__all__ = ["MEAN_KEY", "VAR_KEY", "FedRC", "FedRCAdam", "FedRCAvgM", "fedrc_weighting",
           "gaussian_metrics", "write_edge_checkpoint"]
