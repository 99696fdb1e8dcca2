"""Building models and loading local backbone weights: the parts that need torch."""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path

import torch

from ..errors import FedrcError
from .deeplab import DeepLabV3Plus
from .registry import model_spec
from .resnet import SPECS, ResNet


def build_model(name: str, num_classes: int) -> DeepLabV3Plus:
    spec = model_spec(name)
    block, layers = SPECS[spec.backbone]
    backbone = ResNet(block, layers, base_width=spec.base_width, dilate_last=True)
    return DeepLabV3Plus(backbone, num_classes, spec.aspp_channels, spec.low_channels)


@lru_cache(maxsize=8)
def tensor_specs(name: str, num_classes: int) -> dict[str, tuple[bool, tuple[int, ...]]]:
    """Every state-dict tensor of a model: (floating point?, shape), built on the meta
    device so no memory is allocated (cached: treat the result as read-only)."""
    with torch.device("meta"):
        net = build_model(name, num_classes)
    return {k: (t.is_floating_point(), tuple(t.shape)) for k, t in net.state_dict().items()}


def load_backbone_weights(model: DeepLabV3Plus, path: str | Path) -> list[str]:
    """Load a torchvision-format ResNet state dict from a local file into the backbone.

    Accepts safetensors, or a torch file loaded with ``weights_only=True`` (never unpickles
    arbitrary objects). ``fc.*`` keys are ignored; returns the ignored keys. Any missing key
    or shape mismatch is an error naming the keys.
    """
    p = Path(path)
    if not p.is_file():
        raise FedrcError(f"{p}: no such backbone weights file")
    state = _read_state_dict(p)
    own = model.backbone.state_dict()
    ignored = sorted(k for k in state if k.startswith("fc."))
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mismatched = sorted(
        k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape)
    )
    if missing or unexpected or mismatched:
        parts = []
        for label, keys in (("missing", missing), ("unexpected", unexpected),
                            ("shape mismatch", mismatched)):
            if keys:
                shown = ", ".join(keys[:5]) + (" ..." if len(keys) > 5 else "")
                parts.append(f"{len(keys)} {label} ({shown})")
        raise FedrcError(f"{p}: backbone weights do not fit {type(model.backbone).__name__}: "
                         + "; ".join(parts))
    model.backbone.load_state_dict(state, strict=True)
    return ignored


# What torch.load(weights_only=True) raises for a bad file: the weights-only unpickler's
# refusal of an object (pickle's UnpicklingError, named through torch so that this product
# never imports pickle itself), RuntimeError for a damaged or truncated archive, and the
# rest for cut or unreadable files. Anything else is our bug and surfaces as one.
LOAD_ERRORS = (torch.serialization.pickle.UnpicklingError, RuntimeError, ValueError,
               EOFError, OSError)


def _read_state_dict(p: Path) -> dict[str, torch.Tensor]:
    with open(p, "rb") as fh:
        magic = fh.read(2)
    if magic == b"PK" or p.suffix in (".pt", ".pth"):
        try:
            obj = torch.load(p, map_location="cpu", weights_only=True)
        except LOAD_ERRORS as exc:
            text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip()  # torch's bold codes
            first = text.splitlines()[0] if text else type(exc).__name__
            raise FedrcError(f"{p}: not a loadable torch weights file ({first[:200]})"
                             ) from exc
        if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
            obj = obj["state_dict"]
        if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
            raise FedrcError(f"{p}: does not hold a state dict of tensors")
        return dict(obj)
    from ..formats.safetensors_io import SafetensorsFile

    with SafetensorsFile(p) as f:
        return dict(f.iter_tensors())
