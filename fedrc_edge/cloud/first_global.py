"""`fedrc init`: the round-0 global checkpoint a federation starts from."""

from __future__ import annotations

from pathlib import Path

import torch

from ..codecs import Codec
from ..errors import UsageError
from ..files.guards import check_output
from ..formats.checkpoint import Written, write_checkpoint
from ..formats.header import CodecRecord, Header, ModelRecord, StrategyRecord
from ..formats.provenance import file_input, provenance
from ..formats.signing import CLOUD_ID, SigningKey
from ..maths.labels import default_input_size, target_space
from ..maths.option_values import integer
from ..models import build_model, load_backbone_weights
from ..models.from_checkpoint import check_input_size
from ..strategies import Strategy, is_parameter, state_name


def init_global(
    out: str | Path,
    model: str,
    label_space: str,
    strategy: Strategy,
    input_size: tuple[int, int] | None = None,
    seed: int = 0,
    backbone_weights: str | Path | None = None,
    force: bool = False,
    sign_key: SigningKey | None = None,
    codec: Codec | None = None,
) -> Written:
    """Write the round-0 global checkpoint (signed with ``sign_key`` if given). The input
    size defaults to the label space's (``labels.DEFAULT_INPUT_SIZE``). ``codec``, when
    given and not ``none``, is recorded as the federation's: every contribution to it and
    every global after it is stored with it (formats/codecs.md §4)."""
    integer("--seed", seed)
    check_output(out, [backbone_weights] if backbone_weights is not None else [], force)
    space = target_space(label_space)
    input_size = input_size or default_input_size(label_space)
    check_input_size("--input-size", input_size, error=UsageError)
    torch.manual_seed(seed)
    net = build_model(model, space.num_classes)
    inputs = []
    if backbone_weights is not None:
        load_backbone_weights(net, backbone_weights)
        inputs.append(file_input("backbone-weights", backbone_weights))
    tensors = {k: v.detach().clone() for k, v in net.state_dict().items()}
    tensors.update(initial_state(strategy, tensors))
    config = {"model": model, "label_space": label_space, "input_size": list(input_size),
              "strategy": strategy.to_json()}
    header = Header(
        kind="global", id=CLOUD_ID, round=0,
        model=ModelRecord(model, space.num_classes, space.name, input_size),
        strategy=StrategyRecord.from_json(strategy.to_json()), stats=None, children=(),
        base=None, provenance=provenance(config, inputs, seed=seed),
        codec=None if codec is None or codec.name == "none"
        else CodecRecord.from_json(codec.record()))
    return write_checkpoint(out, header, tensors, force=force, sign_key=sign_key)


def initial_state(strategy: Strategy, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Cloud state a strategy carries from round 0 (zeros), under the reserved prefix."""
    return {state_name(key, name): torch.zeros_like(t, dtype=torch.float32)
            for name, t in tensors.items() if is_parameter(name, t.is_floating_point())
            for key in strategy.node_state("cloud")}
