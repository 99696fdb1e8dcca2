"""A soak (issue 44, item 8): a three-edge federation on moto's S3 server through the
fault-injecting proxy, with faults at a stated rate on every request, SIGKILLs of either
runner at random points, and one full disk (an edge's spill folder, its state folder's
uploads/). Every round closes,
each round's global holds the tensors of the fault-free run's, no multipart upload is
left open, and no step fails but those the test itself killed or starved of disk.

CI runs 2 rounds; ``FEDRC_SOAK_ROUNDS=20`` runs 20 (docs/benchmarks.md gives the
figures). The seed (``FEDRC_SOAK_SEED``, default 44) fixes the faults and the kills."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import safetensors.numpy

from .fault_proxy import Fault, Plan, fault_proxy
from .s3_server import CREDENTIALS, S3Server, s3_server

pytest.importorskip("s3fs", reason="s3fs is in the test extras")
pytest.importorskip("moto", reason="moto[server] is in the test extras")
ROOT = Path(__file__).resolve().parents[1]
BUCKET = "soak"
ROUNDS = int(os.environ.get("FEDRC_SOAK_ROUNDS", "2"))
SEED = int(os.environ.get("FEDRC_SOAK_SEED", "44"))
FAULT_RATE = 0.03  # of every request, a fault of a kind drawn at random
KILL_RATE = 0.25  # of every step, a SIGKILL after a random delay (0.3 to 4 s)
EDGES = {"A": "city-a/veh-a1", "B": "city-b", "C": "city-a/veh-a2"}


@pytest.fixture(scope="module")
def server() -> Iterator[S3Server]:
    with s3_server() as srv:
        srv.client().create_bucket(Bucket=BUCKET)
        yield srv


class RandomFaults:
    """A fault of a random kind on a random FAULT_RATE of the requests (seeded)."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.lock = threading.Lock()
        self.kind = "slowdown"

    def __call__(self, method: str, path: str, headers: dict[str, str]) -> bool:
        with self.lock:
            if self.rng.random() >= FAULT_RATE:
                return False
            kinds = ["slowdown", "reset-before", "reset-after"]
            if method == "GET":
                kinds.append("short-body")
            self.kind = self.rng.choice(kinds)
            return True


class KindedPlan(Plan):
    """A plan whose one fault takes the kind its matcher drew."""

    def take(self, method: str, path: str, headers: dict[str, str]) -> str | None:
        kind = super().take(method, path, headers)
        if kind is None:
            return None
        drawn = self.faults[0].match
        assert isinstance(drawn, RandomFaults)
        self.injected[-1] = (drawn.kind, method, path)
        return drawn.kind


def _env(endpoint: str, **extra: str) -> dict[str, str]:
    return {**os.environ,
            **CREDENTIALS, "AWS_ENDPOINT_URL": endpoint, "PYTHONPATH": str(ROOT), **extra}


def _argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "fedrc_edge.cli", *args, "--json"]


class Steps:
    """Each step run until it succeeds; some killed on purpose, every run counted."""

    def __init__(self, rng: random.Random | None) -> None:
        self.rng = rng
        self.runs = 0
        self.kills = 0
        self.failures: list[str] = []

    def run(self, args: list[str], env: dict[str, str]) -> dict[str, Any]:
        while True:
            self.runs += 1
            p = subprocess.Popen(_argv(*args), cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
            if self.rng is not None and self.rng.random() < KILL_RATE:
                try:
                    p.wait(timeout=self.rng.uniform(0.3, 4.0))
                except subprocess.TimeoutExpired:
                    p.send_signal(signal.SIGKILL)
                    p.communicate()
                    self.kills += 1
                    continue
            out, err = p.communicate(timeout=900)
            if p.returncode == 0:
                doc: dict[str, Any] = json.loads(out)
                return doc
            self.failures.append(f"{args[:2]}: exit {p.returncode}: {err[-600:]}")
            return {}


def _federation(prefix: str, env: dict[str, str], steps: Steps, g0: Path, logs: Path,
                work: Path, full_disk: Any = None) -> None:
    fed = f"s3://{BUCKET}/{prefix}"
    assert steps.run(["cloud", "start", fed, "--base", str(g0), "--quorum", "3",
                      "--rounds", str(ROUNDS)], env)
    for r in range(1, ROUNDS + 1):
        for edge, sub in EDGES.items():
            args = ["edge", "run", fed, str(logs / sub), "--edge-id", edge, "--local-steps",
                    "1", "--state-dir", str(work / prefix / edge), "--once"]
            if full_disk is not None and r == min(2, ROUNDS) and edge == "B":
                starved = full_disk(args, env)
                assert starved, "the full disk's step must fail"
            doc = steps.run(args, env)
            assert doc.get("action") in ("contributed", "nothing-to-do"), (r, edge, doc,
                                                                           steps.failures)
        doc = steps.run(["cloud", "run", fed, "--once"], env)
        assert doc.get("action") == "closed" and doc.get("round") == r, (doc, steps.failures)


def _globals(srv: S3Server, prefix: str, tmp: Path) -> list[dict[str, Any]]:
    c = srv.client()
    keys = sorted(o["Key"] for page in c.get_paginator("list_objects_v2").paginate(
        Bucket=BUCKET, Prefix=f"{prefix}/rounds/") for o in page.get("Contents", [])
        if "/global" in o["Key"])
    out = []
    for k in keys:
        local = tmp / "g.fedrc"
        c.download_file(BUCKET, k, str(local))
        out.append({n: t for n, t in safetensors.numpy.load_file(str(local)).items()
                    if not n.startswith("__")})
    return out


def test_a_federation_survives_faults_kills_and_a_full_disk(
        server: S3Server, example_logs: Path, tmp_path: Path) -> None:
    g0 = tmp_path / "g0.fedrc"
    subprocess.run([sys.executable, "-m", "fedrc_edge.cli", "init", "--model",
                    "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
                    "32x32", "--out", str(g0)], cwd=ROOT, check=True, capture_output=True,
                   env=_env(server.endpoint))
    t0 = time.monotonic()
    clean = Steps(None)
    _federation("clean", _env(server.endpoint), clean, g0, example_logs, tmp_path)
    clean_s = time.monotonic() - t0
    assert not clean.failures

    rng = random.Random(SEED)
    plan = KindedPlan([Fault("slowdown", RandomFaults(rng), times=10**9)])
    steps = Steps(rng)
    disk_failures: list[str] = []

    def full_disk(args: list[str], env: dict[str, str]) -> bool:
        """Edge B's step with its spill folder (its state folder's uploads/) on a full
        1 MiB tmpfs."""
        spill = Path(args[args.index("--state-dir") + 1]) / "uploads"
        spill.mkdir(parents=True, exist_ok=True)
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs",
                                  str(spill)], capture_output=True).returncode == 0
        if not mounted:
            return True  # no small filesystem here: the disk part is not run
        try:
            p = subprocess.run(_argv(*args), cwd=ROOT, env=env, capture_output=True,
                               text=True, timeout=900)
            disk_failures.append(p.stderr.strip().splitlines()[-1] if p.stderr else "")
            return p.returncode == 3 and "No space left on device" in p.stderr
        finally:
            subprocess.run(["umount", str(spill)], check=False)

    t1 = time.monotonic()
    with fault_proxy(server.endpoint, plan) as endpoint:
        _federation("soak", _env(endpoint), steps, g0, example_logs, tmp_path, full_disk)
    soak_s = time.monotonic() - t1
    kinds: dict[str, int] = {}
    for k, _, _ in plan.injected:
        kinds[k] = kinds.get(k, 0) + 1
    print(f"soak: {ROUNDS} rounds, seed {SEED}: {len(plan.injected)} faults in "
          f"{plan.requests} requests {kinds}, {steps.kills} kills, {steps.runs} runs "
          f"(fault-free: {clean.runs}), full disk: {disk_failures}; {soak_s:.0f} s against "
          f"{clean_s:.0f} s fault-free ({soak_s / ROUNDS:.1f} s / {clean_s / ROUNDS:.1f} s "
          "a round)")
    assert not steps.failures, steps.failures
    assert plan.injected and steps.kills
    ref, got = _globals(server, "clean", tmp_path), _globals(server, "soak", tmp_path)
    assert len(ref) == len(got) == ROUNDS + 1
    for r, (a, b) in enumerate(zip(ref, got, strict=True)):
        assert a.keys() == b.keys(), r
        for k in a:
            assert (a[k] == b[k]).all(), (r, k)
    assert not server.client().list_multipart_uploads(Bucket=BUCKET).get("Uploads")
