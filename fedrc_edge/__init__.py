"""fedrc-edge: hierarchical federated segmentation with FedRC aggregation weights."""

__version__ = "0.1.0"
