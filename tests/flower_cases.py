"""The flower extra's tests (collected through tests/test_flower.py: here, where Flower is
installed with its real dependencies, or in .venv-flower). FedRC for Flower users, with
Flower's own machinery: a real `flwr.simulation.run_simulation` (Ray backend, local) whose
SuperNodes report Gaussians and arrays; the aggregate is checked against the paper's
equations written out in numpy (never the classes). Then the client helper against `fedrc
stats`, and a Flower-run edge merged with two ingest-made edges."""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp
from flwr.simulation import run_simulation

from fedrc_edge.cli import main
from fedrc_edge.flower import FedRC, FedRCAdam, gaussian_metrics, write_edge_checkpoint
from fedrc_edge.formats.checkpoint import load_all, read_header

from .test_merge import _fedrc_from_the_paper

# (n, mean, var) each SuperNode reports; node 3's variance is 0: refused, never weighed
CLAIMS = [(10, 120.0, 100.0), (30, 60.0, 30.0), (20, 95.0, 50.0), (5, 90.0, 0.0)]


def _paper(kids: list[tuple[int, float, float]]) -> tuple[list[float], list[float]]:
    """Eqs. 9, 14, 15 written out (test_merge's), and the proportions."""
    weights, _, _ = _fedrc_from_the_paper(kids)
    return weights, [k[0] / sum(c[0] for c in kids) for k in kids]


def _simulate(strategy: Any) -> dict[str, Any]:
    """One Flower round over four SuperNodes: node k returns w = k + 1 everywhere."""
    client, server = ClientApp(), ServerApp()
    out: dict[str, Any] = {}

    @client.train()
    def train(msg: Message, context: Context) -> Message:
        k = int(context.node_config["partition-id"])
        n, mean, var = CLAIMS[k]
        record = ArrayRecord({"w": Array(np.full((2, 3), k + 1.0, dtype=np.float32)),
                              "b": Array(np.arange(3, dtype=np.float32) * (k + 1))})
        metrics = MetricRecord({"num-examples": n, "fedrc-mean": mean, "fedrc-var": var,
                                "partition": k})
        return Message(RecordDict({"arrays": record, "metrics": metrics}), reply_to=msg)

    @server.main()
    def run(grid: Grid, context: Context) -> None:
        start = ArrayRecord({"w": Array(np.zeros((2, 3), np.float32)),
                             "b": Array(np.zeros(3, np.float32))})
        res = strategy.start(grid=grid, initial_arrays=start, num_rounds=1)
        out["arrays"] = {k: v.numpy() for k, v in res.arrays.items()}
        out["metrics"] = dict(res.train_metrics_clientapp[1])
        out["children"] = dict(strategy.children)

    run_simulation(server_app=server, client_app=client, num_supernodes=len(CLAIMS),
                   backend_config={"client_resources": {"num_cpus": 1}})
    return out


@pytest.fixture(scope="module")
def fedrc_round() -> dict[str, Any]:
    return _simulate(FedRC(fraction_evaluate=0.0, min_train_nodes=4, min_available_nodes=4))


def _partitions(result: dict[str, Any]) -> list[int]:
    """Which partition each weighed node was: its value of w (k + 1) identifies it."""
    by_node = result["children"]
    return sorted(next(i for i, c in enumerate(CLAIMS) if c[0] == g["num-examples"])
                  for g in by_node.values())


def test_flowers_simulation_averages_with_the_papers_weights(fedrc_round: dict[str, Any]
                                                             ) -> None:
    good = CLAIMS[:3]
    weights, proportions = _paper(good)
    assert _partitions(fedrc_round) == [0, 1, 2]  # node 3 (variance 0) was left out
    got = dict(zip(fedrc_round["metrics"]["fedrc-node-ids"],
                   fedrc_round["metrics"]["fedrc-weights"], strict=True))
    n_of = {node: g["num-examples"] for node, g in fedrc_round["children"].items()}
    for node, w in got.items():
        k = next(i for i, c in enumerate(good) if c[0] == n_of[node])
        assert w == pytest.approx(weights[k], rel=1e-12)
    assert sorted(fedrc_round["metrics"]["fedrc-proportions"]) == pytest.approx(
        sorted(proportions), rel=1e-12)
    n = sum(k[0] for k in good)  # the round's parent, Eq. 9
    assert fedrc_round["metrics"]["num-examples"] == n
    assert fedrc_round["metrics"]["fedrc-mean"] == pytest.approx(
        sum(k[0] * k[1] for k in good) / n, rel=1e-12)
    assert fedrc_round["metrics"]["fedrc-var"] == pytest.approx(
        sum(k[0] ** 2 * k[2] for k in good) / n ** 2, rel=1e-12)
    expect_w = sum(w * (k + 1.0) for k, w in enumerate(weights))
    w_key, b_key = "w", "b"
    assert np.allclose(fedrc_round["arrays"][w_key], expect_w, rtol=1e-6, atol=0)
    assert np.allclose(fedrc_round["arrays"][b_key], np.arange(3) * expect_w, rtol=1e-6)
    assert not np.isclose(expect_w, sum(p * (k + 1.0) for k, p in enumerate(proportions)))


def test_fedadam_composes_with_fedrcs_weights() -> None:
    """FedRCAdam: Flower's FedAdam server step (round 1: m = (1 - b1) d, v = (1 - b2) d^2)
    on FedRC's average d, from a start of zeros, written out here."""
    eta, b1, b2, tau = 0.1, 0.9, 0.99, 1e-3
    res = _simulate(FedRCAdam(fraction_evaluate=0.0, min_train_nodes=4, min_available_nodes=4,
                              eta=eta, beta_1=b1, beta_2=b2, tau=tau))
    weights, _ = _paper(CLAIMS[:3])
    avg = sum(w * (k + 1.0) for k, w in enumerate(weights))
    m, v = (1 - b1) * avg, (1 - b2) * avg ** 2
    eta_norm = eta * math.sqrt(1 - b2 ** 2) / (1 - b1 ** 2)
    w_key = "w"
    assert np.allclose(res["arrays"][w_key], eta_norm * m / (math.sqrt(v) + tau), rtol=1e-5)


def test_gaussian_metrics_are_fedrc_stats(example_logs: Path) -> None:
    from fedrc_edge.vehicle_logs.reader import VehicleLog

    vehicle = example_logs / "city-a" / "veh-a1"
    frames = [f.image for log in sorted(vehicle.glob("*.mcap")) for f in VehicleLog(log).frames()]
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["stats", str(vehicle), "--json"]) == 0
    doc = json.loads(buf.getvalue())
    v = next(x for x in doc["vehicles"] if x["id"] == "veh-a1")
    got = gaussian_metrics(frames)
    assert got == {"num-examples": v["n"], "fedrc-mean": v["mean"], "fedrc-var": v["var"]}
    batched = gaussian_metrics([np.stack(frames[:4]), np.stack(frames[4:])])  # B x H x W x 3
    assert batched == got


def test_a_flower_run_edge_merges_beside_ingest_made_edges(tmp_path: Path,
                                                          example_logs: Path) -> None:
    """A Flower edge (its model, its clients' Gaussians, signed) merged by `fedrc merge
    --base --trusted-keys` with two ingest-made edges: the global equals the three edges'
    tensors weighed by the paper's weights over their headers' Gaussians (numpy)."""
    for who in ("cloud", "city-a", "city-b", "city-f"):
        assert main(["keys", "new", "--out", str(tmp_path / "keys" / who)]) == 0
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0), "--sign-key",
                 str(tmp_path / "keys" / "cloud.key"), "--max-weight", "1"]) == 0  # the paper's
    edges = []
    for city in ("city-a", "city-b"):
        out = tmp_path / f"{city}.fedrc"
        assert main(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", city,
                     "--local-steps", "1", "--sign-key", str(tmp_path / "keys" / f"{city}.key"),
                     "--out", str(out)]) == 0
        edges.append(out)
    from fedrc_edge.formats.signing import load_roster, load_signing_key

    _, base = load_all(g0)
    flower = {k: v + 5e-4 if v.is_floating_point() else v for k, v in base.items()
              if not k.startswith("__")}
    children = {"veh-x": {"num-examples": 12, "fedrc-mean": 80.0, "fedrc-var": 40.0},
                "veh-y": {"num-examples": 8, "fedrc-mean": 100.0, "fedrc-var": 90.0}}
    f = write_edge_checkpoint(tmp_path / "city-f.fedrc", flower, children, g0, "city-f",
                              sign_key=load_signing_key(tmp_path / "keys" / "city-f.key"),
                              roster=load_roster(tmp_path / "keys"))
    edges.append(Path(f.path))
    g1 = tmp_path / "g1.fedrc"
    assert main(["merge", *map(str, edges), "--base", str(g0), "--trusted-keys",
                 str(tmp_path / "keys"), "--out", str(g1)]) == 0
    heads = [read_header(e) for e in edges]
    assert heads[2].stats is not None and heads[2].stats.n == 20
    weights, _ = _paper([(h.stats.n, h.stats.mean, h.stats.var) for h in heads
                         if h.stats is not None])
    _, merged = load_all(g1)
    ts = [load_all(e)[1] for e in edges]
    name = "classifier.weight"
    expect = sum(w * t[name].double().numpy() for w, t in zip(weights, ts, strict=True))
    assert np.allclose(merged[name].double().numpy(), expect, rtol=1e-6, atol=1e-7)
    kids = {c.id: c.weight for c in read_header(g1).children}
    assert kids["city-f"] == pytest.approx(weights[2], rel=1e-12)
