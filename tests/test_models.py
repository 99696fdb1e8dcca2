"""DeepLabv3+ and ResNet backbones with torchvision's names."""

from __future__ import annotations

from pathlib import Path

import pytest
import safetensors.torch
import torch

from fedrc_edge.errors import FedrcError
from fedrc_edge.models import MODELS, build_model, load_backbone_weights, parameter_count
from fedrc_edge.models.resnet import SPECS, ResNet

# torchvision.models.resnetXX(num_classes=1000) parameter counts (from torchvision's docs)
TORCHVISION_PARAMS = {"resnet18": 11_689_512, "resnet34": 21_797_672, "resnet50": 25_557_032,
                      "resnet101": 44_549_160}


@pytest.mark.parametrize("name", sorted(TORCHVISION_PARAMS))
def test_resnets_match_torchvision(name: str) -> None:
    block, layers = SPECS[name]
    net = ResNet(block, layers, dilate_last=False, num_classes=1000)
    assert parameter_count(net) == TORCHVISION_PARAMS[name]
    keys = set(net.state_dict())
    for k in ("conv1.weight", "bn1.running_mean", "bn1.num_batches_tracked",
              "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
              "layer2.0.downsample.1.running_var", "layer4.1.bn2.bias", "fc.weight", "fc.bias"):
        assert k in keys
    if name in ("resnet50", "resnet101"):
        assert "layer4.2.conv3.weight" in keys


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_model_segments_at_input_resolution(name: str) -> None:
    torch.manual_seed(0)
    model = build_model(name, 19).eval()
    with torch.no_grad():
        out = model(torch.zeros(1, 3, 64, 96))
    assert out.shape == (1, 19, 64, 96)


def test_output_stride_16_with_aspp_rates() -> None:
    model = build_model("deeplabv3plus-resnet50", 19)
    low, high = model.backbone.features(torch.zeros(1, 3, 128, 128))
    assert low.shape[-1] == 32 and high.shape[-1] == 8  # strides 4 and 16
    rates = [b[0].dilation[0] for b in list(model.aspp.convs)[1:4]]
    assert rates == [6, 12, 18]
    assert model.low_proj[0].out_channels == 48


def _torchvision_like_state(name: str) -> dict[str, torch.Tensor]:
    block, layers = SPECS[name]
    torch.manual_seed(1)
    return ResNet(block, layers, dilate_last=False, num_classes=1000).state_dict()


def test_backbone_weights_load_from_safetensors_and_pth(tmp_path: Path) -> None:
    state = _torchvision_like_state("resnet18")
    st_path, pth_path = tmp_path / "r18.safetensors", tmp_path / "r18.pth"
    safetensors.torch.save_file({k: v.contiguous() for k, v in state.items()}, str(st_path))
    torch.save(state, pth_path)
    for path in (st_path, pth_path):
        model = build_model("deeplabv3plus-resnet18", 19)
        ignored = load_backbone_weights(model, path)
        assert ignored == ["fc.bias", "fc.weight"]
        assert torch.equal(model.backbone.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])


def test_mismatched_backbone_is_reported(tmp_path: Path) -> None:
    state = _torchvision_like_state("resnet50")
    p = tmp_path / "r50.safetensors"
    safetensors.torch.save_file({k: v.contiguous() for k, v in state.items()}, str(p))
    model = build_model("deeplabv3plus-resnet18", 19)
    with pytest.raises(FedrcError, match="unexpected .*shape mismatch"):
        load_backbone_weights(model, p)


def test_pickled_objects_are_not_loaded(tmp_path: Path) -> None:
    p = tmp_path / "evil.pth"
    torch.save({"conv1.weight": torch.zeros(1), "x": object()}, p)  # noqa: S614
    with pytest.raises(FedrcError, match="not a loadable torch weights file"):
        load_backbone_weights(build_model("deeplabv3plus-tiny", 11), p)


def test_the_registry_states_each_models_parameter_count() -> None:
    """`fedrc models` lists the registry's counts without building (or importing torch)."""
    for spec in MODELS.values():
        assert spec.parameters == parameter_count(build_model(spec.name, 19)), spec.name


@pytest.mark.parametrize("classes", [1, 11, 19, 23, 32, 151])
def test_the_shipped_tensor_table_is_each_models_own(classes: int) -> None:
    """The table `merge` checks edges against is, for every model and class count, the
    state dict of the model built (on the meta device; so is a dtype's kind), and it is
    the one in use: it records these sources and this torch release."""
    from fedrc_edge.models import build as built
    from fedrc_edge.models import tensor_specs, tensor_table

    assert tensor_table._current() is not None, \
        "tensor_table.json is stale: run scripts/write_tensor_table.py"
    for name in MODELS:
        net = build_model(name, classes)
        want = {k: (t.is_floating_point(), tuple(t.shape)) for k, t in net.state_dict().items()}
        shipped = tensor_table.shipped_specs(name, classes)
        assert shipped is not None and list(shipped.items()) == list(want.items()), name
        assert tensor_specs(name, classes) == want == built.tensor_specs(name, classes)


def test_a_stale_tensor_table_is_not_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                          ) -> None:
    """A table recording other sources, another torch release, or none at all gives way to
    the build."""
    from fedrc_edge.models import tensor_specs, tensor_table

    real = tensor_table.TABLE.read_text()
    cases = {"sources": real.replace(tensor_table.sources_sha256(), "0" * 64),
             "torch": real.replace(f'"torch": "{tensor_table.torch_release()}"',
                                   '"torch": "1.0"'),
             "absent": None}
    for what, text in cases.items():
        table = tmp_path / f"{what}.json"
        if text is not None:
            assert text != real, what
            # a table that would answer wrongly if it were read
            table.write_text(text.replace('"classes"', "7"))
        monkeypatch.setattr(tensor_table, "TABLE", table)
        tensor_table._current.cache_clear()
        tensor_table.shipped_specs.cache_clear()
        assert tensor_table.shipped_specs("deeplabv3plus-tiny", 19) is None, what
        assert tensor_specs("deeplabv3plus-tiny", 19)["classifier.bias"] == (True, (19,)), what
    tensor_table._current.cache_clear()
    tensor_table.shipped_specs.cache_clear()


def test_no_torch_distribution_takes_no_table(monkeypatch: pytest.MonkeyPatch) -> None:
    """A torch that no installed distribution names (torch not yet imported) matches no
    table's release: the build answers, nothing fails."""
    import sys
    from importlib import metadata

    from fedrc_edge.models import tensor_table

    def unknown(name: str) -> str:
        raise metadata.PackageNotFoundError(name)

    monkeypatch.delitem(sys.modules, "torch")
    monkeypatch.setattr(metadata, "version", unknown)
    assert tensor_table.torch_release() == ""
