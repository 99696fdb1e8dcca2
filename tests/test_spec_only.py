"""Files written from `formats/` alone, as a third party would: the containers and headers
come from the official writers (safetensors, mcap, mcap-ros2, the Foxglove protobuf
schemas) and TOML text, with only the fields the spec calls required, and nothing of
fedrc_edge's own writers. Each goes through every command that reads it. The model's
weights are the model class's (what a third party would train), and every expected
statistic is computed here from the spec's equations with numpy."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors.torch
import torch
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from fedrc_edge.cli import main

MODEL = {"name": "deeplabv3plus-tiny", "num_classes": 11, "label_space": "camvid11",
         "input_size": [32, 32]}
PROVENANCE = {"tool": "third-party", "version": "1", "created_at": "2026-01-01T00:00:00Z",
              "command": "by hand", "config": {}, "seed": None, "torch": "n/a",
              "device": "n/a", "inputs": []}
# formats/vehicle-log.md §2: sensor_msgs/msg/Image in ROS 2's own text
IMAGE_DEF = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def _run(*argv: str) -> tuple[int, Any]:
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    text = out.getvalue()
    assert code == 0, (argv, err.getvalue())
    return code, json.loads(text) if "--json" in argv else text


def _weights(scale: float = 0.0) -> dict[str, torch.Tensor]:
    from fedrc_edge.models import build_model

    torch.manual_seed(0)
    sd = build_model(MODEL["name"], MODEL["num_classes"]).state_dict()
    return {k: (v + scale if v.is_floating_point() and not k.endswith("running_var") else v)
            for k, v in sd.items()}


def _checkpoint(path: Path, header: dict[str, Any], tensors: dict[str, torch.Tensor]) -> Path:
    safetensors.torch.save_file(tensors, str(path), metadata={"fedrc": json.dumps(header)})
    return path


def _global(path: Path) -> Path:
    """formats/checkpoint.md §3, the required fields of a round-0 global."""
    return _checkpoint(path, {
        "format": "fedrc-checkpoint", "version": 1, "kind": "global", "id": "cloud",
        "round": 0, "model": MODEL, "strategy": {"name": "fedrc", "weighting": "fedrc"},
        "stats": None, "children": [], "base": None, "provenance": PROVENANCE}, _weights())


def _pool(kids: list[tuple[int, float, float]]) -> tuple[int, float, float]:
    """DESIGN Eq. 8: n = Σn_k, μ = Σ n_k μ_k / n, δ² = Σ n_k² δ²_k / n²."""
    n = sum(k[0] for k in kids)
    return (n, math.fsum(k[0] * k[1] for k in kids) / n,
            math.fsum(k[0] ** 2 * k[2] for k in kids) / n ** 2)


def _edge(path: Path, ident: str, base: Path, kids: list[tuple[int, float, float]],
          scale: float) -> Path:
    """An edge checkpoint with no `frames`, `files`, `steps` or `signer` (all optional)."""
    n, mean, var = _pool(kids)
    sha = hashlib.sha256(base.read_bytes()).hexdigest()
    children = [{"id": f"{ident}-v{i}", "kind": "vehicle", "n": k[0], "mean": k[1],
                 "var": k[2], "distance": 0.0, "weight": 0.5, "proportion": 0.5}
                for i, k in enumerate(kids)]
    return _checkpoint(path, {
        "format": "fedrc-checkpoint", "version": 1, "kind": "edge", "id": ident, "round": 1,
        "model": MODEL, "strategy": {"name": "fedrc", "weighting": "fedrc"},
        "stats": {"n": n, "mean": mean, "var": var}, "children": children,
        "base": {"sha256": sha, "round": 0}, "provenance": PROVENANCE}, _weights(scale))


def _images(seed: int, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8),
             rng.integers(0, 11, (12, 16), dtype=np.uint8)) for _ in range(count)]


def _log(path: Path, frames: list[tuple[np.ndarray, np.ndarray]],
         space: str | None = "camvid11") -> Path:
    """formats/vehicle-log.md: sensor_msgs/msg/Image rgb8 images and mono8 masks paired by
    stamp; the fedrc metadata record (§4) only names the label space, when given (the
    vehicle id is the folder's name)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        w = Ros2Writer(fh)
        if space is not None:
            w._writer.add_metadata("fedrc", {"label_space": space})
        schema = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_DEF)
        for i, (img, mask) in enumerate(frames):
            hdr = {"stamp": {"sec": i, "nanosec": 0}, "frame_id": "cam"}
            h, wd = mask.shape
            w.write_message("/camera/image", schema, {
                "header": hdr, "height": h, "width": wd, "encoding": "rgb8", "is_bigendian": 0,
                "step": wd * 3, "data": img.tobytes()}, log_time=i)
            w.write_message("/camera/labels", schema, {
                "header": hdr, "height": h, "width": wd, "encoding": "mono8",
                "is_bigendian": 0, "step": wd, "data": mask.tobytes()}, log_time=i)
        w.finish()
    return path


def _vehicle_gaussian(frames: list[tuple[np.ndarray, np.ndarray]]) -> tuple[int, float, float]:
    """DESIGN Eqs. 6-7 from exact integer sums."""
    mus, vs = [], []
    for img, _ in frames:
        x = img.astype(np.int64).ravel()
        n_px, s1, s2 = x.size, int(x.sum()), int((x * x).sum())
        mus.append(s1 / n_px)
        vs.append((n_px * s2 - s1 * s1) / (n_px * (n_px - 1)))
    n = len(frames)
    return n, math.fsum(mus) / n, math.fsum(vs) / n ** 2


@pytest.fixture
def logs(tmp_path: Path) -> tuple[Path, dict[str, list[tuple[np.ndarray, np.ndarray]]]]:
    """A folder as `fedrc import` lays it out: one subfolder per edge, and test/."""
    root = tmp_path / "logs"
    frames = {"city-a/veh-1": _images(1, 3), "city-a/veh-2": _images(2, 2),
              "city-b/veh-3": _images(3, 3), "test/seq": _images(4, 2)}
    for where, fr in frames.items():
        _log(root / where / "drive.mcap", fr)
    return root, frames


def test_a_spec_only_global_through_every_reader(tmp_path: Path, logs: Any) -> None:
    root, _ = logs
    g0 = _global(tmp_path / "g0.fedrc")
    _, doc = _run("inspect", str(g0), "--json")
    assert doc["header"]["kind"] == "global" and doc["signature"]["signed"] is False
    assert doc["sha256"] == hashlib.sha256(g0.read_bytes()).hexdigest()
    _, ev = _run("evaluate", str(g0), str(root / "test"), "--label-space", "camvid11", "--json")
    assert set(ev["dataset"]) >= {"mIoU", "mPrecision", "mRecall", "mF1"}
    pred = tmp_path / "p.mcap"
    _run("predict", str(g0), str(root / "test"), "--label-space", "camvid11", "--out", str(pred))
    with open(pred, "rb") as fh:
        topics = {ch.topic for ch in make_reader(fh).get_summary().channels.values()}
    assert "/fedrc/prediction" in topics
    ts = tmp_path / "m.pt"
    _run("export", str(g0), "--torchscript", str(ts))
    assert ts.stat().st_size > 0
    e = tmp_path / "e.fedrc"
    _run("ingest", str(root / "city-a"), "--base", str(g0), "--edge-id", "city-a",
         "--label-space", "camvid11", "--local-steps", "1", "--out", str(e))
    _run("merge", str(e), "--base", str(g0), "--out", str(tmp_path / "g1.fedrc"))


def test_spec_only_edges_merge_and_inspect(tmp_path: Path) -> None:
    """Two edges with only the required fields (no `frames`: issue 21, item 1) merge with
    the spec-only base; the cloud's Gaussian is Eq. 9 of theirs, computed here."""
    g0 = _global(tmp_path / "g0.fedrc")
    ka, kb = [(10, 100.0, 20.0), (10, 120.0, 40.0)], [(6, 60.0, 30.0), (2, 70.0, 10.0)]
    a = _edge(tmp_path / "a.fedrc", "city-a", g0, ka, 0.01)
    b = _edge(tmp_path / "b.fedrc", "city-b", g0, kb, 0.02)
    _, doc = _run("inspect", str(a), "--json")
    assert doc["header"]["stats"] == {"n": 20, "mean": 110.0, "var": 15.0}  # by hand
    out = tmp_path / "g1.fedrc"
    _, res = _run("merge", str(a), str(b), "--base", str(g0), "--out", str(out), "--json")
    n, mean, var = _pool([_pool(ka), _pool(kb)])
    assert res["stats"]["n"] == n == 28
    assert res["stats"]["mean"] == pytest.approx(mean, rel=1e-12)
    assert res["stats"]["var"] == pytest.approx(var, rel=1e-12)
    with safetensors.safe_open(str(out), "pt") as f:  # readable by safetensors itself
        header = json.loads(f.metadata()["fedrc"])
    assert [c["id"] for c in header["children"]] == ["city-a", "city-b"]
    assert header["base"]["sha256"] == hashlib.sha256(g0.read_bytes()).hexdigest()


def test_a_spec_only_vehicle_log_through_every_reader(tmp_path: Path, logs: Any) -> None:
    root, frames = logs
    log = root / "city-a" / "veh-1" / "drive.mcap"
    _, doc = _run("inspect", str(log), "--json")
    assert doc["pairs"] == 3
    _, st = _run("stats", str(root / "city-a"), "--label-space", "camvid11", "--no-cache",
                 "--json")
    got = {v["id"]: (v["n"], v["mean"], v["var"]) for v in st["vehicles"]}
    for vid in ("veh-1", "veh-2"):
        n, mean, var = _vehicle_gaussian(frames[f"city-a/{vid}"])
        assert got[vid][0] == n
        assert got[vid][1] == pytest.approx(mean, rel=1e-12)
        assert got[vid][2] == pytest.approx(var, rel=1e-12)
    bare = _log(tmp_path / "bare" / "veh-9" / "drive.mcap", frames["city-b/veh-3"], None)
    _, st = _run("stats", str(bare.parent.parent), "--label-space", "camvid11", "--no-cache",
                 "--json")
    assert st["vehicles"][0]["n"] == 3
    g0 = _global(tmp_path / "g0.fedrc")
    for folder in (root / "city-a", bare.parent.parent):
        _run("ingest", str(folder), "--base", str(g0), "--edge-id", "city-a", "--label-space",
             "camvid11", "--local-steps", "1", "--out", str(tmp_path / f"{folder.name}.fedrc"))
        _run("evaluate", str(g0), str(folder), "--label-space", "camvid11")
        _run("predict", str(g0), str(folder), "--label-space", "camvid11", "--out",
             str(tmp_path / f"{folder.name}.mcap"))


def test_a_spec_only_experiment_file(tmp_path: Path, logs: Any) -> None:
    """formats/experiment.md: only the required keys (logs, out, one [[strategy]])."""
    root, _ = logs
    exp = tmp_path / "exp.toml"
    exp.write_text(f'logs = "{root}"\nout = "{tmp_path / "out"}"\n\n'
                   '[[strategy]]\nname = "fedrc"\n')
    _run("simulate", str(exp))
    rows = (tmp_path / "out" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("run,strategy,seed,round,definition,mIoU")
    assert rows[0].endswith(",group,bytes_up,bytes_down")  # formats/experiment.md
    cells = [r.split(",") for r in rows[1:]]
    whole = [c for c in cells if c[-3] == ""]  # "" is the whole test set
    assert len(whole) == 10 * 2  # the default 10 rounds, two definitions each
    assert all(int(c[-2]) > 0 and int(c[-1]) > 0 for c in cells)  # bytes up and down
    groups = {c[-3] for c in cells} - {""}
    assert len(rows) == 1 + 10 * 2 * (1 + len(groups))  # and each test subfolder the same
    assert (tmp_path / "out" / "convergence-paper.png").stat().st_size > 0


def test_a_spec_only_predictions_file_reads_back(tmp_path: Path) -> None:
    """formats/predictions.md's topics written with the Foxglove schemas: `inspect` reads
    it as the MCAP it is."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap_protobuf.writer import Writer as ProtobufWriter

    path = tmp_path / "pred.mcap"
    with open(path, "wb") as fh:
        w = ProtobufWriter(fh)
        for topic, enc, ch in (("/camera/image", "rgb8", 3), ("/fedrc/prediction", "mono8", 1),
                               ("/fedrc/overlay", "rgb8", 3)):
            msg = RawImage(width=4, height=2, encoding=enc, step=4 * ch, data=bytes(8 * ch))
            msg.timestamp.FromNanoseconds(5)
            w.write_message(topic, msg, log_time=5, publish_time=5)
        w.finish()
    _, doc = _run("inspect", str(path), "--json")
    assert set(doc["topics"]) == {"/camera/image", "/fedrc/prediction", "/fedrc/overlay"}
    assert doc["topics"]["/fedrc/prediction"]["type"] == "foxglove.RawImage"


def test_a_field_a_check_needs_is_required_by_the_spec(tmp_path: Path) -> None:
    """`steps` is optional, except in FedNova edges (formats/checkpoint.md §3): a FedNova
    edge without it is refused with one line naming the file and the field."""
    import contextlib
    import io

    g0 = tmp_path / "g0.fedrc"
    _checkpoint(g0, {
        "format": "fedrc-checkpoint", "version": 1, "kind": "global", "id": "cloud",
        "round": 0, "model": MODEL, "strategy": {"name": "fednova", "weighting": "proportion",
                                                "tiers": "both"},
        "stats": None, "children": [], "base": None, "provenance": PROVENANCE}, _weights())
    edges = []
    for ident, kids in (("a", [(4, 90.0, 10.0)]), ("b", [(6, 95.0, 12.0)])):
        e = _edge(tmp_path / f"{ident}.fedrc", ident, g0, kids, 0.01)
        with safetensors.safe_open(str(e), "pt") as f:
            header = json.loads(f.metadata()["fedrc"])
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
        header["strategy"] = {"name": "fednova", "weighting": "proportion", "tiers": "both"}
        if ident == "a":
            header["steps"] = 3.0
        edges.append(_checkpoint(e, header, tensors))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["merge", *map(str, edges), "--base", str(g0), "--out",
                     str(tmp_path / "g1.fedrc")])
    assert code == 3
    assert err.getvalue().strip() == (f"error: {edges[1]}: steps: None: strategy fednova "
                                      "needs it (> 0) in every edge header "
                                      "(formats/checkpoint.md §3)")
