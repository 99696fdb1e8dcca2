"""A city that trains its vehicles with Flower joins a fedrc federation as an edge: the
result of its Flower rounds written as an edge checkpoint (formats/checkpoint.md) with the
children's Gaussians, their weights, the base it started from and its provenance, which
`fedrc merge --base` and `fedrc cloud run` check and merge beside ingest-made edges."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..edge.edge_round import open_base
from ..errors import FedrcError
from ..formats.checkpoint import Written, write_checkpoint
from ..formats.header import BaseRef, ChildRecord, GaussianRecord, Header
from ..formats.provenance import file_input, provenance
from ..formats.signing import Roster, SigningKey
from ..strategies import strategy_from_json
from .strategy import MEAN_KEY, VAR_KEY, fedrc_weighting


def write_edge_checkpoint(out: str | Path, arrays: Any, children: Mapping[str, Mapping[str, Any]],
                          base: str | Path, edge_id: str, sign_key: SigningKey | None = None,
                          roster: Roster | None = None, force: bool = False) -> Written:
    """Write edge ``edge_id``'s checkpoint: ``arrays`` (a torch state dict, or the
    ``ArrayRecord`` Flower's strategy returned) are the edge's model after its Flower
    rounds from the global ``base``; ``children`` maps each client (vehicle) id to its
    ``gaussian_metrics``. Signed with ``sign_key`` (as `--sign-key`); with ``roster`` the
    base must be the cloud's. The model must be the base's, tensor for tensor, and the
    base's strategy one that keeps no state between rounds (its state is not in Flower's
    arrays)."""
    b = open_base(base, roster)
    strategy = strategy_from_json(b.header.strategy.to_json(), f"{base}: strategy")
    if strategy.keeps_state() or strategy.upward():
        raise FedrcError(f"{base}: strategy {strategy.name} hands state up from each edge; "
                         "a Flower-run edge carries only the model")
    if not children:
        raise FedrcError("an edge checkpoint needs its children's statistics")
    state = arrays.to_torch_state_dict() if hasattr(arrays, "to_torch_state_dict") else arrays
    tensors = _model_tensors(dict(state), b.tensors, b.header, str(base))
    ids = sorted(children)
    stats = [(int(children[i]["num-examples"]), float(children[i][MEAN_KEY]),
              float(children[i][VAR_KEY])) for i in ids]
    cw = fedrc_weighting(stats)
    chosen = strategy.chosen_weights(cw, b.header.round + 1)
    held = strategy.bound(chosen)
    bounded = strategy.max_weight is not None
    kids = tuple(ChildRecord(i, "vehicle", n, m, v, d, w, p, fedrc_weight=f, frames=n,
                             uncapped_weight=u if bounded else None)
                 for i, (n, m, v), d, w, p, f, u in zip(ids, stats, cw.distances, held,
                                                         cw.proportion, cw.fedrc, chosen,
                                                         strict=True))
    config = {"edge_id": edge_id, "trained_by": "flower", "children": len(ids),
              "weighting": strategy.weighting}
    header = Header(kind="edge", id=edge_id, round=b.header.round + 1, model=b.header.model,
                    strategy=b.header.strategy,
                    stats=GaussianRecord(cw.parent.n, cw.parent.mean, cw.parent.var),
                    children=kids, base=BaseRef(b.sha256, b.header.round),
                    provenance=provenance(config, [file_input("base", base, b.sha256)]))
    return write_checkpoint(out, header, tensors, force=force, sign_key=sign_key)


def _model_tensors(state: dict[str, Any], base: Mapping[str, torch.Tensor], header: Header,
                   where: str) -> dict[str, torch.Tensor]:
    """The edge's model tensors in the base's names, shapes and dtypes."""
    from ..formats.checkpoint import STATE_PREFIX

    names = [n for n in base if not n.startswith(STATE_PREFIX) and not n.startswith("__")]
    missing = sorted(set(names) - set(state))
    if missing:
        raise FedrcError(f"the arrays lack tensor {missing[0]!r} of {where}'s model "
                         f"{header.model.name}")
    out = {}
    for n in names:
        t = torch.as_tensor(state[n])
        if tuple(t.shape) != tuple(base[n].shape):
            raise FedrcError(f"tensor {n!r}: shape {tuple(t.shape)}, the model's "
                             f"{tuple(base[n].shape)}")
        out[n] = t.to(base[n].dtype).contiguous()
    return out
