"""Every strategy's client hooks with the model's parameters on another device than the CPU
tensors they were given (the start, the states, the cloud's state), as on a GPU: the meta
device refuses mixing devices as CUDA does, so a hook that forgets to move a tensor fails
here on a CPU-only machine (FedProx once subtracted CPU start weights from CUDA
parameters)."""

from __future__ import annotations

import pytest
import torch

from fedrc_edge.strategies import ALGORITHMS, ClientContext, make_strategy

SHAPES = {"conv.weight": (4, 3, 3, 3), "conv.bias": (4,)}


def _cpu(value: float) -> dict[str, torch.Tensor]:
    return {k: torch.full(s, value) for k, s in SHAPES.items()}


def _variants() -> list[tuple[str, dict[str, object]]]:
    out: list[tuple[str, dict[str, object]]] = []
    for name, cls in sorted(ALGORITHMS.items()):
        out.append((name, {}))
        for p in cls.params:
            out += [(name, {p.name: c}) for c in p.choices if c != p.default]
    return out


@pytest.mark.parametrize(("name", "values"), _variants(),
                         ids=[f"{n}-{v}" if v else n for n, v in _variants()])
def test_client_hooks_follow_the_parameters_device(name: str, values: dict[str, object]
                                                   ) -> None:
    strategy = make_strategy(name, None, values)
    ctx = ClientContext(
        start=_cpu(0.5),
        state={key: _cpu(0.1) for key in strategy.vehicle_state},
        down={key: _cpu(0.2) for key in strategy.node_state("cloud")},
        label_pixels=[10, 20, 30, 40], edge_label_pixels=[20, 20, 30, 50],
        global_label_pixels=[30, 25, 25, 60], lr=0.01)
    hooks = strategy.client(ctx)
    params = {k: torch.empty(s, device="meta", requires_grad=True)
              for k, s in SHAPES.items()}
    for _ in range(2):  # a second step reuses whatever the hooks cached
        extra = hooks.extra_loss(params)
        assert extra is None or extra.device.type == "meta"
        for p in params.values():
            p.grad = torch.empty_like(p)
        hooks.after_backward(params)
    if hooks.class_weights is not None:
        assert hooks.class_weights.device.type == "cpu"  # training moves it, once
    try:
        out = hooks.finish(_cpu(0.4), 2)  # trained weights come back on the CPU (training.py)
    except NotImplementedError as exc:
        # a hook that copies what it kept on the device back to the CPU (SCAFFOLD's gradient
        # sums, ``.cpu()``): right on CUDA; the meta device holds no data to copy
        assert "Cannot copy out of meta tensor" in str(exc)
        return
    for tensors in (*out.state.values(), *out.up.values()):
        for t in tensors.values():
            assert t.device.type == "cpu"
