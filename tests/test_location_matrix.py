"""Every argument that takes a location, on every kind of location, in the combinations a
user types (a local statistics cache beside remote logs, remote state beside local logs,
folders that do not exist yet): one loop of init -> stats -> ingest -> merge -> evaluate ->
inspect -> predict -> export, each location's kind chosen per case, against moto's S3
server. Every case's tensors, metrics, statistics and predictions equal the all-local run's
bit for bit. What was written is read back with boto3 and safetensors, not with the tool.

Roles x kinds: the cyclic cases give every role every kind, each beside roles of the other
two kinds; the uniform cases give every role one kind; two more are named for what users
type most. Every state folder and statistics cache is a new folder (``new/``)."""

from __future__ import annotations

import contextlib
import io
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import safetensors.torch
import torch
from mcap.reader import make_reader

from fedrc_edge.cli import main
from fedrc_edge.files import backends

from .s3_server import CREDENTIALS, S3Server, s3_server

pytest.importorskip("s3fs", reason="s3fs is in the test extras")
pytest.importorskip("moto", reason="moto[server] is in the test extras")
BUCKET = "matrix"
KINDS = ("local", "file", "s3")
# every location a command takes, by what it holds
ROLES = ("logs", "g0", "edge", "g1", "state", "cache", "predictions", "model")
CASES = {
    **{f"all-{k}": dict.fromkeys(ROLES, k) for k in ("file", "s3")},
    **{f"cycle-{s}": {r: KINDS[(i + s) % 3] for i, r in enumerate(ROLES)} for s in range(3)},
    # the two a user types most, named: a local cache beside remote logs, remote state
    # beside local logs
    "s3-logs-local-cache": {**dict.fromkeys(ROLES, "local"), "logs": "s3"},
    "local-logs-s3-state": {**dict.fromkeys(ROLES, "local"), "state": "s3"},
}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory, example_logs_dir: Path
          ) -> Iterator[S3Server]:
    with s3_server() as srv:
        saved = {k: os.environ.get(k) for k in [*CREDENTIALS, "AWS_ENDPOINT_URL",
                                                backends.OPTIONS_ENV]}
        os.environ.update(CREDENTIALS)
        os.environ["AWS_ENDPOINT_URL"] = srv.endpoint
        os.environ.pop(backends.OPTIONS_ENV, None)
        srv.client().create_bucket(Bucket=BUCKET)
        srv.upload_tree(example_logs_dir, BUCKET, "logs")
        try:
            yield srv
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


@pytest.fixture(scope="module")
def example_logs_dir() -> Path:
    from fedrc_edge.experiments.demo import example_logs

    return example_logs()


def _run(*argv: str) -> str:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    assert code == 0, (argv, err.getvalue())
    return out.getvalue()


class Places:
    """Where each role lives in one case, and how to bring a file back to read it."""

    def __init__(self, name: str, kinds: dict[str, str], local: Path, logs: Path,
                 store: S3Server) -> None:
        self.kinds, self.local, self.store, self.name = kinds, local, store, name
        self.logs_dir = logs
        local.mkdir(parents=True)

    def at(self, role: str, name: str) -> str:
        kind = self.kinds[role]
        if role == "logs":
            path = self.logs_dir / name
            return {"local": str(path), "file": f"file://{path}",
                    "s3": f"s3://{BUCKET}/logs/{name}"}[kind]
        if kind == "s3":
            return f"s3://{BUCKET}/{self.name}/{role}/{name}"
        folder = self.local / role
        if role not in ("state", "cache"):  # --out needs its folder; state and cache do not
            folder.mkdir(exist_ok=True)
        return str(folder / name) if kind == "local" else f"file://{folder / name}"

    def fetch(self, role: str, name: str) -> Path:
        """The file as written, read back without the tool (boto3 for s3://)."""
        if self.kinds[role] != "s3":
            return self.local / role / name
        dest = self.local / f"fetched-{role}-{name}"
        self.store.client().download_file(BUCKET, f"{self.name}/{role}/{name}", str(dest))
        return dest


def _without_log(topic: str, data: bytes) -> Any:
    """A frame's metrics name the log they came from, as it was given; the rest must agree."""
    if topic != "/fedrc/metrics":
        return data
    return {k: v for k, v in json.loads(data).items() if k != "log"}


def _loop(p: Places) -> dict[str, Any]:
    """The whole loop through the command line; returns what must not depend on where."""
    logs_a, test = p.at("logs", "city-a"), p.at("logs", "test")
    _run("init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
         "32x48", "--strategy", "scaffold", "--out", p.at("g0", "g0.fedrc"))
    stats = json.loads(_run("stats", logs_a, "--cache-dir", p.at("cache", "new"), "--json"))
    _run("ingest", logs_a, "--base", p.at("g0", "g0.fedrc"), "--edge-id", "city-a",
         "--out", p.at("edge", "a.fedrc"), "--local-steps", "2", "--device", "cpu",
         "--state-dir", p.at("state", "new/a"), "--stats-cache", p.at("cache", "new"))
    _run("merge", p.at("edge", "a.fedrc"), "--base", p.at("g0", "g0.fedrc"), "--out",
         p.at("g1", "g1.fedrc"))
    metrics = json.loads(_run("evaluate", p.at("g1", "g1.fedrc"), test, "--device", "cpu",
                              "--json"))
    inspected = json.loads(_run("inspect", p.at("g1", "g1.fedrc"), "--json"))
    _run("predict", p.at("g1", "g1.fedrc"), test, "--device", "cpu", "--out",
         p.at("predictions", "p.mcap"))
    _run("export", p.at("g1", "g1.fedrc"), "--torchscript", p.at("model", "m.pt"))
    out: dict[str, Any] = {
        "stats": [{k: v for k, v in veh.items() if k != "files"} for veh in stats["vehicles"]],
        "metrics": {k: metrics[k] for k in ("confusion", "paper", "dataset")},
        "round": inspected["header"]["round"],
    }
    for role, name in (("g0", "g0.fedrc"), ("edge", "a.fedrc"), ("g1", "g1.fedrc")):
        out[name] = safetensors.torch.load_file(str(p.fetch(role, name)))
    with open(p.fetch("predictions", "p.mcap"), "rb") as fh:
        out["predictions"] = [(c.topic, m.log_time, _without_log(c.topic, m.data))
                              for _, c, m in make_reader(fh).iter_messages()]
    # the file's metadata names its source checkpoint, which differs by kind; the weights
    out["model"] = dict(torch.jit.load(str(p.fetch("model", "m.pt"))).state_dict())
    state = p.at("state", "new/a")
    if p.kinds["state"] == "s3":
        keys = {o["Key"] for o in p.store.client().list_objects_v2(
            Bucket=BUCKET, Prefix=f"{p.name}/state/")["Contents"]}
        assert f"{p.name}/state/new/a/CURRENT" in keys
    else:
        assert (Path(state.removeprefix("file://")) / "CURRENT").is_file()
    return out


@pytest.fixture(scope="module")
def reference(store: S3Server, tmp_path_factory: pytest.TempPathFactory,
              example_logs_dir: Path) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("matrix")
    return _loop(Places("ref", dict.fromkeys(ROLES, "local"), root / "ref", example_logs_dir,
                        store))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    return bool(a == b)


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_location_on_every_kind(case: str, store: S3Server, reference: dict[str, Any],
                                      tmp_path: Path, example_logs_dir: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    got = _loop(Places(case, CASES[case], tmp_path / case, example_logs_dir, store))
    for key, want in reference.items():
        assert _same(got[key], want), (case, key)
