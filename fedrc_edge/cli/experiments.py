"""Experiments: `demo` (the loop on the bundled logs), `simulate` and `report`."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from ..errors import FedrcError, UsageError
from .common import (
    LOCAL,
    LOCALS,
    ConfigOpt,
    DeviceOpt,
    JsonOpt,
    TensorboardOpt,
    emit,
)


def demo(
    out: Annotated[
        Path | None, typer.Option(**LOCAL, help="Folder for the demo's files (default: a new "
                                          "temporary folder).")
    ] = None,
    rounds: Annotated[int, typer.Option(help="Rounds of ingest + merge.")] = 3,
    device: DeviceOpt = "auto",
    as_json: JsonOpt = False,
) -> None:
    """The whole loop on the bundled example logs: init, ingest on two cities, merge,
    evaluate; about 5 s on 2 idle CPU cores, once installed."""
    from ..experiments.demo import run_demo

    if rounds < 1:
        raise UsageError("--rounds must be at least 1")
    if out is not None and out.exists() and any(out.iterdir()):
        raise FedrcError(f"{out} is not empty; the demo writes into a new or empty folder")
    def say(line: str) -> None:
        if not as_json:
            sys.stdout.write(line + "\n")

    doc = run_demo(out, rounds, say, device)
    if as_json:
        emit(doc, True, "")


def simulate(
    experiment: Annotated[Path, typer.Argument(**LOCALS, help="EXPERIMENT.toml (see examples/).")],
    device: Annotated[str | None, typer.Option(help="Override the experiment's device.")] = None,
    shard: Annotated[
        str, typer.Option(help="K/N: run the K-th of every N runs, so that N processes share "
                               "the machine and the output folder (e.g. 2 one-thread shards "
                               "on 2 cores, OMP_NUM_THREADS=1).")
    ] = "1/1",
    config: ConfigOpt = None,
    tensorboard: TensorboardOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run strategies x seeds x rounds of init, ingest per edge, merge and evaluate through
    the same files and code as those commands; resumable; writes metrics.csv and the report."""
    from ..experiments.simulation import simulate as run_sim

    try:
        k, n = (int(v) for v in shard.split("/"))
    except ValueError as exc:
        raise UsageError(f"--shard wants K/N, got {shard!r}") from exc

    def say(line: str) -> None:
        sys.stderr.write(line + "\n")

    res = run_sim(experiment, say, device, (k, n), tensorboard)
    emit(res.to_json(), as_json, f"metrics: {res.metrics}\nreport: {res.report.markdown}\n"
         f"{res.seconds:.0f} s")


def report(
    out: Annotated[Path, typer.Argument(**LOCALS, help="A simulate output folder.")],
    as_json: JsonOpt = False,
) -> None:
    """Rebuild the report (curves, rounds-to-target, final table, Gaussians) from
    metrics.csv."""
    from ..experiments.report import write_report

    res = write_report(out)
    emit(res.to_json(), as_json, f"report: {res.markdown}")
