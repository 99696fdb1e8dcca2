"""A city that trains its vehicles with Flower and joins a fedrc federation as an edge.

A Flower app (ServerApp + ClientApp, Flower's Message API) on the bundled example logs:
each SuperNode is one vehicle, trains the tiny DeepLabv3+ from the round's global for a few
steps and reports its Gaussian (``fedrc_edge.flower.gaussian_metrics``); the ServerApp
averages with ``fedrc_edge.flower.FedRC`` and writes the result as a fedrc edge checkpoint
(``write_edge_checkpoint``), which `fedrc merge --base` takes beside ingest-made edges.
Run with Flower's simulation engine (Ray, one CPU a SuperNode):

    python examples/flower/app.py G0.fedrc OUT.fedrc EDGE_ID [--rounds N] [--sign-key KEY]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from flwr.app import ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp
from flwr.simulation import run_simulation

import fedrc_edge as fe
from fedrc_edge.edge.frames import preprocess, to_tensors
from fedrc_edge.flower import FedRC, gaussian_metrics, write_edge_checkpoint
from fedrc_edge.formats.signing import load_signing_key
from fedrc_edge.maths.labels import SPACES
from fedrc_edge.vehicle_logs.reader import VehicleLog

LOGS = Path(fe.__file__).parent / "data" / "example_logs"
VEHICLES = [LOGS / "city-a" / "veh-a1", LOGS / "city-a" / "veh-a2",
            LOGS / "city-b" / "veh-b1", LOGS / "city-b" / "veh-b2"]
ARGS = argparse.Namespace()

client = ClientApp()
server = ServerApp()


@client.train()
def train(msg: Message, context: Context) -> Message:
    """One vehicle: its frames, a few Adam steps from the global, its Gaussian."""
    vehicle = VEHICLES[int(context.node_config["partition-id"])]
    head = fe.read_header(ARGS.base)
    model = fe.build_model(head.model.name, head.model.num_classes)
    model.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    frames = [f for log in sorted(vehicle.glob("*.mcap")) for f in VehicleLog(log).frames()]
    space = SPACES[head.model.label_space]
    x, y = to_tensors([preprocess(f.image, f.mask, space, head.model.input_size)
                       for f in frames])
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    model.train()
    for _ in range(ARGS.steps):
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(model(x), y, ignore_index=255)
        loss.backward()
        opt.step()
    metrics = {**gaussian_metrics(f.image for f in frames), "train-loss": float(loss.detach())}
    return Message(RecordDict({"arrays": ArrayRecord(model.state_dict()),
                               "metrics": MetricRecord(metrics)}), reply_to=msg)


@server.main()
def main(grid: Grid, context: Context) -> None:
    """The city's rounds with FedRC's weights, then its edge checkpoint."""
    strategy = FedRC(fraction_evaluate=0.0, min_train_nodes=len(VEHICLES),
                     min_available_nodes=len(VEHICLES))
    start = ArrayRecord(fe.load_state_dict(ARGS.base))
    result = strategy.start(grid=grid, initial_arrays=start, num_rounds=ARGS.rounds)
    children = {f"node-{node}": g for node, g in sorted(strategy.children.items())}
    key = None if ARGS.sign_key is None else load_signing_key(ARGS.sign_key)
    written = write_edge_checkpoint(ARGS.out, result.arrays, children, ARGS.base,
                                    ARGS.edge_id, sign_key=key)
    print(f"wrote {written.path} (edge {ARGS.edge_id}, {len(children)} Flower clients) "
          f"sha256 {written.sha256}")


def cli() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("base", help="the round's global checkpoint (fedrc init, or a global)")
    p.add_argument("out", help="the edge checkpoint to write")
    p.add_argument("edge_id", help="this city's edge id")
    p.add_argument("--rounds", type=int, default=1, help="Flower rounds in the city")
    p.add_argument("--steps", type=int, default=2, help="local steps a vehicle a round")
    p.add_argument("--sign-key", default=None, help="the edge's key (fedrc keys new)")
    p.parse_args(namespace=ARGS)
    run_simulation(server_app=server, client_app=client, num_supernodes=len(VEHICLES),
                   backend_config={"client_resources": {"num_cpus": 1}})


if __name__ == "__main__":
    cli()
