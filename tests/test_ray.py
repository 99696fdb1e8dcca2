"""`--executor ray` on a real local Ray runtime (2 CPUs): the same results as in-process,
bit for bit, and a vehicle whose worker is killed retried once, then refused."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from fedrc_edge.cloud.first_global import init_global
from fedrc_edge.edge.edge_round import IngestOptions, ingest
from fedrc_edge.edge.executors import LocalExecutor, RayExecutor, VehicleJob, run_vehicle_job
from fedrc_edge.edge.training import TrainConfig, TrainResult
from fedrc_edge.errors import FedrcError
from fedrc_edge.formats.checkpoint import load_all
from fedrc_edge.strategies import make_strategy
from fedrc_edge.vehicle_logs.fleet import ReadOptions, fleet_stats

ray = pytest.importorskip("ray", reason="Ray is in the test extras")
CFG = TrainConfig((32, 48), batch_size=4, local_steps=2)


@pytest.fixture(scope="module")
def runtime() -> Iterator[None]:
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    os.environ.setdefault("RAY_worker_niceness", "0")  # as RayExecutor starts its own
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _g0(tmp_path: Path, strategy: str) -> Path:
    g = tmp_path / f"g0-{strategy}.fedrc"
    init_global(g, "deeplabv3plus-tiny", "camvid11", make_strategy(strategy), (32, 48))
    return g


def _ingest(logs: Path, g0: Path, out: Path, executor: object, state: Path | None = None
            ) -> dict[str, torch.Tensor]:
    opts = IngestOptions("city-a", CFG, read=ReadOptions(), device="cpu", state_dir=state,
                         executor=executor)  # type: ignore[arg-type]
    return load_all(ingest([logs], g0, out, opts).path)[1]


@pytest.mark.parametrize("strategy", ["fedrc", "scaffold"])
def test_ray_ingest_is_bit_identical_to_in_process(runtime: None, tmp_path: Path,
                                                   example_logs: Path, strategy: str) -> None:
    g0 = _g0(tmp_path, strategy)
    state = strategy == "scaffold"
    local = _ingest(example_logs / "city-a", g0, tmp_path / "local.fedrc", LocalExecutor(),
                    tmp_path / "s-local" if state else None)
    remote = _ingest(example_logs / "city-a", g0, tmp_path / "ray.fedrc", RayExecutor(),
                     tmp_path / "s-ray" if state else None)
    assert local.keys() == remote.keys()
    assert all(torch.equal(local[k], remote[k]) for k in local)


def test_ray_stats_equal_local_stats(runtime: None, example_logs: Path) -> None:
    dirs = [example_logs / "city-a", example_logs / "city-b"]
    here = fleet_stats(dirs, ReadOptions()).to_json()
    there = fleet_stats(dirs, ReadOptions(), executor=RayExecutor()).to_json()
    assert here == there


def test_ray_tasks_read_logs_from_s3_with_the_storage_options(
        runtime: None, example_logs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Workers of a runtime that was already up get `--storage-option`s with each task (the
    endpoint and keys here are nowhere else: not in the workers' environment)."""
    pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    from fedrc_edge.files import backends

    from .s3_server import CREDENTIALS, s3_server

    with s3_server() as srv:
        c = srv.client()
        c.create_bucket(Bucket="fleet")
        srv.upload_tree(example_logs / "city-a", "fleet", "city-a")
        monkeypatch.delenv("AWS_ENDPOINT_URL", raising=False)
        monkeypatch.setenv(backends.OPTIONS_ENV, "")
        backends.configure({"endpoint_url": srv.endpoint,
                           "key": CREDENTIALS["AWS_ACCESS_KEY_ID"],
                           "secret": CREDENTIALS["AWS_SECRET_ACCESS_KEY"]})
        there = fleet_stats(["s3://fleet/city-a"], ReadOptions(), executor=RayExecutor())
    here = fleet_stats([example_logs / "city-a"], ReadOptions())
    assert [f.sha256 for f in there.files] == [f.sha256 for f in here.files]
    assert there.to_json()["edge"] == here.to_json()["edge"]


def _dying(marker: Path, always: bool):  # type: ignore[no-untyped-def]
    def task(job: VehicleJob) -> TrainResult:
        if job.vehicle_id == "veh-a1" and (always or not marker.exists()):
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)  # the worker dies mid-task
        return run_vehicle_job(job)
    return task


def test_a_killed_vehicle_task_is_retried_once(runtime: None, tmp_path: Path,
                                               example_logs: Path) -> None:
    g0 = _g0(tmp_path, "fedrc")
    local = _ingest(example_logs / "city-a", g0, tmp_path / "local.fedrc", LocalExecutor())
    once = _ingest(example_logs / "city-a", g0, tmp_path / "once.fedrc",
                   RayExecutor(task=_dying(tmp_path / "killed-once", always=False)))
    assert (tmp_path / "killed-once").exists()  # it was killed, and the retry succeeded
    assert all(torch.equal(local[k], once[k]) for k in local)
    with pytest.raises(FedrcError, match="vehicle 'veh-a1': its Ray task failed and its "
                                         "retry failed too"):
        _ingest(example_logs / "city-a", g0, tmp_path / "never.fedrc",
                RayExecutor(task=_dying(tmp_path / "killed-always", always=True)))
    assert not (tmp_path / "never.fedrc").exists()
    assert not list(tmp_path.glob("never.fedrc*"))  # no temp file left either


def test_cli_stats_and_simulate_on_ray(runtime: None, tmp_path: Path, example_logs: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    import csv
    import json

    from fedrc_edge.cli import main

    args = ["stats", str(example_logs / "city-a"), "--no-cache", "--json"]
    assert main(args) == 0
    here = json.loads(capsys.readouterr().out)
    assert main([*args, "--executor", "ray"]) == 0
    assert json.loads(capsys.readouterr().out) == here
    exp = tmp_path / "exp.toml"
    exp.write_text(f'''logs = "{example_logs}"
test = "{example_logs / 'test'}"
out = "{tmp_path / 'out'}"
input_size = [32, 48]
rounds = 1
local_steps = 1
batch_size = 4
executor = "ray"
[[strategy]]
name = "fedavg"
''')
    assert main(["simulate", str(exp)]) == 0
    with open(tmp_path / "out" / "metrics.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["group"] == ""]  # the whole test set
        assert len(rows) == 2  # one round, both definitions


def test_ray_address_needs_the_ray_executor(capsys: pytest.CaptureFixture[str],
                                            example_logs: Path) -> None:
    from fedrc_edge.cli import main

    assert main(["stats", str(example_logs / "city-a"), "--ray-address", "auto"]) == 2
    assert "--ray-address needs --executor ray" in capsys.readouterr().err
