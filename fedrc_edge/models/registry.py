"""The registered models: their names and what they are, without torch (so that commands
that need no model, `fedrc models` among them, start without it)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import FedrcError


@dataclass(frozen=True)
class ModelSpec:
    name: str
    backbone: str
    base_width: int
    aspp_channels: int
    low_channels: int
    summary: str
    parameters: int  # with 19 classes, as `fedrc models` lists them (tested against the model)


MODELS: dict[str, ModelSpec] = {
    s.name: s
    for s in [
        ModelSpec("deeplabv3plus-tiny", "resnet18", 16, 64, 16,
                  "ResNet-18 layout at 1/4 width; for tests and CPU demos", 1_045_635),
        ModelSpec("deeplabv3plus-resnet18", "resnet18", 64, 256, 48, "DeepLabv3+ on ResNet-18",
                  16_607_667),
        ModelSpec("deeplabv3plus-resnet50", "resnet50", 64, 256, 48,
                  "DeepLabv3+ on ResNet-50 (as the authors' code)", 40_351_667),
        ModelSpec("deeplabv3plus-resnet101", "resnet101", 64, 256, 48,
                  "DeepLabv3+ on ResNet-101", 59_343_795),
    ]
}


def model_spec(name: str) -> ModelSpec:
    spec = MODELS.get(name)
    if spec is None:
        raise FedrcError(f"unknown model {name!r}; choose one of {', '.join(MODELS)}")
    return spec
