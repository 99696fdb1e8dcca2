"""Model registry: names and what they are (no torch needed); building them and loading
local backbone weights live in ``build`` and are imported on first use, so that commands
that need no model start without torch."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import ClaimError, FedrcError
from .registry import MODELS, ModelSpec, model_spec

if TYPE_CHECKING:
    from torch import nn

    from ..formats.header import ModelRecord
    from .deeplab import DeepLabV3Plus


def check_model_header(where: str, model: ModelRecord) -> None:
    """A header's model record names a known model whose class count is its label space's."""
    from ..maths.labels import SPACES

    if model.name not in MODELS:
        raise FedrcError(f"{where}: model.name: unknown model {model.name!r}; this tool "
                         f"knows {', '.join(MODELS)}")
    space = SPACES.get(model.label_space)
    if space is None:
        raise FedrcError(f"{where}: model.label_space: unknown label space "
                         f"{model.label_space!r}")
    if space.num_classes != model.num_classes:
        raise FedrcError(f"{where}: model.num_classes: {model.num_classes} contradicts label "
                         f"space {space.name!r} ({space.num_classes} classes)")


TensorSpec = tuple[bool, tuple[int, ...]]  # (floating point?, shape)


def check_model_tensors(where: str, model: str, expected: Mapping[str, TensorSpec],
                        actual: Mapping[str, tuple[str, tuple[int, ...]]]) -> None:
    """The file's model tensors (name -> (safetensors dtype, shape)) are the named model's."""
    missing = sorted(set(expected) - set(actual))
    extra = sorted(set(actual) - set(expected))
    if missing:
        raise ClaimError(where, f"tensor {missing[0]!r}", f"missing; model {model!r} has it"
                         + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    if extra:
        raise ClaimError(where, f"tensor {extra[0]!r}", f"is not a tensor of model {model!r}")
    for name, (floating, shape) in expected.items():
        dtype, got = actual[name]
        if got != shape:
            raise ClaimError(where, f"tensor {name!r}", f"shape {list(got)}, model {model!r} "
                             f"has {list(shape)}")
        if (dtype in ("F64", "F32", "F16", "BF16")) != floating:
            raise ClaimError(where, f"tensor {name!r}", f"dtype {dtype} does not fit model "
                             f"{model!r}")


def build_model(name: str, num_classes: int) -> DeepLabV3Plus:
    """DeepLabv3+ of a registered name with ``num_classes`` outputs (torchvision names)."""
    from .build import build_model as build

    return build(name, num_classes)


def tensor_specs(name: str, num_classes: int) -> dict[str, tuple[bool, tuple[int, ...]]]:
    """Every state-dict tensor of a model: (floating point?, shape), without allocating:
    from the shipped table (``tensor_table``) while it is this installation's, else from a
    build of the model on the meta device."""
    from .tensor_table import shipped_specs

    shipped = shipped_specs(name, num_classes)
    if shipped is not None:
        return shipped
    from .build import tensor_specs as specs

    return specs(name, num_classes)


def parameter_count(model: nn.Module) -> int:
    """Learnable values of a model."""
    return sum(p.numel() for p in model.parameters())


def load_backbone_weights(model: DeepLabV3Plus, path: str | Path) -> list[str]:
    """Load a torchvision-format ResNet state dict from a local file into the backbone; see
    ``build.load_backbone_weights``."""
    from .build import load_backbone_weights as load

    return load(model, path)


__all__ = ["MODELS", "ModelSpec", "build_model", "check_model_header", "load_backbone_weights",
           "model_spec", "parameter_count", "tensor_specs"]
