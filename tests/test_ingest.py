"""Local training and `fedrc ingest` at the edge; `evaluate` and `demo` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fedrc_edge.cli import main
from fedrc_edge.cloud.first_global import init_global
from fedrc_edge.edge.edge_round import IngestOptions, ingest
from fedrc_edge.edge.frames import VehicleFrames
from fedrc_edge.edge.training import TrainConfig, batches
from fedrc_edge.errors import FedrcError, UsageError
from fedrc_edge.formats.checkpoint import load_all, read_header
from fedrc_edge.maths.labels import SPACES
from fedrc_edge.strategies import make_strategy
from fedrc_edge.strategies.fedir import importance_weights
from fedrc_edge.vehicle_logs.fleet import ReadOptions, fleet_stats

CFG = TrainConfig((32, 48), batch_size=4, local_steps=2)


@pytest.fixture
def g0(tmp_path: Path) -> Path:
    p = tmp_path / "g0.fedrc"
    init_global(p, "deeplabv3plus-tiny", "camvid11", make_strategy("fedrc"), (32, 48), seed=0)
    return p


def _ingest(logs: Path, base: Path, out: Path, cfg: TrainConfig = CFG, **kw: object) -> dict:
    opts = IngestOptions("city-a", cfg, read=ReadOptions(), **kw)  # type: ignore[arg-type]
    return ingest([logs], base, out, opts)


def test_same_inputs_and_seed_give_identical_tensors(tmp_path: Path, g0: Path,
                                                     example_logs: Path) -> None:
    a = _ingest(example_logs / "city-a", g0, tmp_path / "a.fedrc", seed=3, device="cpu")
    b = _ingest(example_logs / "city-a", g0, tmp_path / "b.fedrc", seed=3, device="cpu")
    _, ta = load_all(a.path)
    _, tb = load_all(b.path)
    assert ta.keys() == tb.keys()
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    c = _ingest(example_logs / "city-a", g0, tmp_path / "c.fedrc", seed=4, device="cpu")
    _, tc = load_all(c.path)
    assert not all(torch.equal(ta[k], tc[k]) for k in ta)


def test_edge_checkpoint_header(tmp_path: Path, g0: Path, example_logs: Path) -> None:
    res = _ingest(example_logs / "city-a", g0, tmp_path / "a.fedrc", edge_rounds=2)
    h = read_header(res.path).to_json()
    assert h["kind"] == "edge" and h["id"] == "city-a" and h["round"] == 1
    assert h["base"]["round"] == 0
    kids = h["children"]
    assert [k["id"] for k in kids] == ["veh-a1", "veh-a2"]
    assert sum(k["weight"] for k in kids) == pytest.approx(1.0)
    for k in kids:
        assert k["steps"] == 4 and k["frames"] == 10 and k["skipped"] == 0
        assert np.isfinite(k["final_loss"])
        assert k["files"][0]["sha256"] and k["files"][0]["frames"] == 10
    roles = [i["role"] for i in h["provenance"]["inputs"]]
    assert roles == ["base", "log", "log"]
    assert h["provenance"]["config"]["training"]["lr"] == 3e-4  # the paper's recipe
    assert h["provenance"]["config"]["edge_rounds"] == 2


def test_ingest_refusals(tmp_path: Path, g0: Path, example_logs: Path) -> None:
    edge = _ingest(example_logs / "city-a", g0, tmp_path / "a.fedrc").path
    with pytest.raises(FedrcError, match="--force"):
        _ingest(example_logs / "city-a", g0, tmp_path / "a.fedrc")
    with pytest.raises(FedrcError, match="starts from a global checkpoint"):
        _ingest(example_logs / "city-a", Path(edge), tmp_path / "x.fedrc")
    with pytest.raises(FedrcError, match="predicts .camvid11.: start from a checkpoint made"):
        ingest([example_logs / "city-a"], g0, tmp_path / "y.fedrc",
               IngestOptions("a", CFG, read=ReadOptions(label_space="cityscapes-trainid")))
    sg = tmp_path / "scaffold.fedrc"
    init_global(sg, "deeplabv3plus-tiny", "camvid11", make_strategy("scaffold"), (32, 48))
    with pytest.raises(UsageError, match="--state-dir"):
        _ingest(example_logs / "city-a", sg, tmp_path / "z.fedrc")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FedrcError, match="no .mcap logs"):
        _ingest(tmp_path / "empty", g0, tmp_path / "w.fedrc")


def test_batches_respect_steps_epochs_and_batchnorm(example_logs: Path) -> None:
    files = sorted((example_logs / "city-a" / "veh-a1").glob("*.mcap"))
    frames = VehicleFrames(files, SPACES["camvid11"], (16, 24))
    rng = np.random.default_rng(0)
    sizes = [len(b) for b in batches(frames, TrainConfig((16, 24), batch_size=3,
                                                         local_epochs=2), rng)]
    assert sizes == [3, 3, 4, 3, 3, 4]  # 10 frames: a lone last frame joins the batch before
    sizes = [len(b) for b in batches(frames, TrainConfig((16, 24), batch_size=8,
                                                         local_steps=5), rng)]
    assert sizes == [8, 2, 8, 2, 8]


def test_streaming_beyond_the_cache_sees_every_frame(example_logs: Path) -> None:
    files = sorted((example_logs / "city-a" / "veh-a1").glob("*.mcap"))
    small = VehicleFrames(files, SPACES["camvid11"], (16, 24), cache_frames=3)
    big = VehicleFrames(files, SPACES["camvid11"], (16, 24), cache_frames=100)
    rng = np.random.default_rng(1)
    a = sorted(s.mask.tobytes() for s in small.epoch(rng))
    b = sorted(s.mask.tobytes() for s in big.epoch(rng))
    assert a == b and len(a) == 10
    assert small._cache == []  # nothing retained: it streams every epoch


def test_fedir_weights_are_the_ratio_of_distributions() -> None:
    w = importance_weights([10, 30, 60, 0], [50, 50, 0, 0])
    assert w.tolist() == pytest.approx([0.1 / 0.5, 0.3 / 0.5, 0.0, 0.0])


def test_evaluate_and_demo_commands(tmp_path: Path, example_logs: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--rounds", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["rounds"][0]["paper"]["mIoU"] is not None
    g = out / "global-r1.fedrc"
    assert main(["evaluate", str(g), str(example_logs / "test"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["frames"] == 8 and set(ev) >= {"paper", "dataset", "classes"}
    # the dataset-level mIoU by its textbook definition from the confusion matrix
    # ([truth][prediction]; classes that are neither in the truth nor predicted left out)
    cm = np.asarray(ev["confusion"], dtype=np.float64)
    tp = np.diag(cm)
    union = cm.sum(0) + cm.sum(1) - tp
    expect = 100.0 * float(np.mean(tp[union > 0] / union[union > 0]))
    assert ev["dataset"]["mIoU"] == pytest.approx(expect, rel=1e-12)
    assert doc["rounds"][0]["dataset"]["mIoU"] == pytest.approx(expect, rel=1e-12)
    assert main(["demo", "--out", str(out)]) == 3  # not empty: nothing overwritten


def test_one_decode_per_frame_cold_or_warm_and_the_same_result(
        tmp_path: Path, g0: Path, example_logs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A cold ingest decodes each labelled frame's image and mask once (the statistics pass
    keeps them for training); a warm one (statistics cached) decodes them once in training.
    Both train on the same samples: the checkpoints' tensors are bit-identical."""
    import fedrc_edge.vehicle_logs.images as images

    calls = []
    real = images._imdecode

    def counting(*args: object, **kw: object) -> object:
        calls.append(1)
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(images, "_imdecode", counting)
    fleet_stats([example_logs / "city-a"], ReadOptions())  # one pass: every frame once
    once = len(calls)
    assert once >= 20  # 20 labelled frames, their compressed images and masks
    cfg = TrainConfig((32, 48), batch_size=4, local_epochs=2)
    read = ReadOptions(cache_dir=tmp_path / "cache")
    results = []
    for name in ("cold.fedrc", "warm.fedrc"):
        calls.clear()
        res = ingest([example_logs / "city-a"], g0, tmp_path / name,
                     IngestOptions("city-a", cfg, read=read, device="cpu"))
        assert len(calls) == once, name  # two epochs, one decode
        results.append(load_all(res.path)[1])
    cold, warm = results
    assert all(torch.equal(cold[k], warm[k]) for k in cold)
