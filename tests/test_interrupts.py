"""Ctrl-C and Ray's start: one line and an end by SIGINT (status 130 in a shell) from the
console script, a Ctrl-C or SIGTERM that Python dropped raised again at the next progress
tick or poll, KeyboardInterrupt from ``main`` in-process (a test's own Ctrl-C is never
swallowed), and ``--executor ray`` without an address always on a fresh local runtime of
its own, whatever cluster Ray's recorded-cluster file names, started only after the inputs
are checked."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from fedrc_edge.applications import inspect as inspect_module
from fedrc_edge.cli import main

ROOT = Path(__file__).resolve().parents[1]
HANG = 120  # seconds after which a run counts as hung: a bound, not a measurement


def _default_sigint() -> None:
    """In the child: Ctrl-C as a terminal gives it, whatever the suite inherited (a shell
    starts background jobs with SIGINT ignored, and Python then never raises
    KeyboardInterrupt)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _fedrc(args: list[str], env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "fedrc_edge", *args], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, **(env or {})}, preexec_fn=_default_sigint)


def _wait_for(proc: subprocess.Popen[str], ready: object) -> None:
    """Poll until ``ready()`` (or the process ended, which the caller's asserts report)."""
    import time

    for _ in range(HANG * 10):
        if ready() or proc.poll() is not None:  # type: ignore[operator]
            return
        time.sleep(0.1)


def _interrupt(proc: subprocess.Popen[str]) -> tuple[int, str]:
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=HANG)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("Ctrl-C did not stop the command") from None
    return proc.returncode, err



@pytest.fixture
def stale_ray() -> Iterator[dict[str, str]]:
    """A Ray temp folder (short: Ray's socket paths must fit 107 bytes) whose
    recorded-cluster file names a cluster that is long dead."""
    with tempfile.TemporaryDirectory(prefix="r", dir="/tmp") as d:
        (Path(d) / "ray").mkdir()
        (Path(d) / "ray" / "ray_current_cluster").write_text("127.0.0.1:9")
        yield {"RAY_TMPDIR": d, "RAY_ADDRESS": ""}


def _sessions(env: dict[str, str]) -> list[Path]:
    return sorted((Path(env["RAY_TMPDIR"]) / "ray").glob("session_2*"))


def test_main_re_raises_ctrl_c_in_process(monkeypatch: pytest.MonkeyPatch, g0: Path) -> None:
    def interrupted(*args: object, **kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(inspect_module, "inspect_file", interrupted)
    with pytest.raises(KeyboardInterrupt):
        main(["inspect", str(g0)])


DROPPED = """
import os, signal, sys, weakref
from fedrc_edge.runtime.interrupts import Stopped, record_interrupts
from fedrc_edge.runtime.polling import poll
from fedrc_edge.runtime.progress import LineProgress

SIGNAL = getattr(signal, sys.argv[1])
record_interrupts()
line = LineProgress("t")
line.phase("training", 10, "steps")


def callback(ref):  # Python ignores what a weakref callback raises
    os.kill(os.getpid(), SIGNAL)
    sum(range(1000))


class Frame:
    pass


def step():
    held = Frame()
    watch = weakref.ref(held, callback)
    del held
    print("carried on", flush=True)
    if sys.argv[2] == "tick":
        line.advance()
    return "step done"


try:
    if SIGNAL == signal.SIGINT:
        step()
    else:
        poll(step, lambda r: False, once=False, interval=3600, say=print)
except (KeyboardInterrupt, Stopped) as exc:
    print("raised again:", type(exc).__name__, flush=True)
"""


@pytest.mark.parametrize(("name", "where", "said"), [
    ("SIGINT", "tick", ["carried on", "raised again: KeyboardInterrupt"]),
    ("SIGTERM", "tick", ["carried on", "raised again: Stopped"]),
    ("SIGTERM", "poll", ["carried on", "step done", "raised again: Stopped"])])
def test_a_signal_python_dropped_is_raised_again(name: str, where: str, said: list[str]
                                                 ) -> None:
    """The CI hang: Ctrl-C landed in importlib's module-lock callback during one of torch's
    lazy imports, Python printed "Exception ignored" and training went on. A progress tick
    raises the signal again; a poller's step with no tick after it, the poller's loop (once
    the step's line is said, and before it sleeps an hour)."""
    proc = subprocess.run([sys.executable, "-c", DROPPED, name, where], cwd=ROOT, text=True,
                          capture_output=True, timeout=HANG, preexec_fn=_default_sigint)
    assert "Exception ignored" in proc.stderr, proc.stderr
    assert proc.stdout.splitlines() == said, proc.stderr


def test_ctrl_c_during_ingest_is_one_line_and_an_end_by_sigint(tmp_path: Path, g0: Path,
                                                       example_logs: Path) -> None:
    out, cache = tmp_path / "e.fedrc", tmp_path / "cache"
    proc = _fedrc(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id",
                   "a", "--local-steps", "100000", "--stats-cache", str(cache), "--out",
                   str(out)])
    _wait_for(proc, lambda: any(cache.glob("*.json")))  # statistics done: training now
    code, err = _interrupt(proc)
    assert code == -signal.SIGINT, err
    lines = err.strip().splitlines()
    assert lines[-1] == ("interrupted: nothing written; run the same command again to "
                         "start over"), lines
    assert "Traceback" not in err
    assert not out.exists() and list(tmp_path.glob(".e.fedrc*")) == []


needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="Ray is in the test extras")


@needs_ray
def test_ray_without_an_address_never_joins_a_recorded_cluster(
        tmp_path: Path, g0: Path, example_logs: Path, stale_ray: dict[str, str]) -> None:
    """A mistyped folder is refused before Ray starts (no session made); a good run starts
    a fresh runtime of its own beside the stale record and gives the in-process result."""
    proc = _fedrc(["ingest", str(tmp_path / "nosuch"), "--base", str(g0), "--edge-id", "a",
                   "--out", str(tmp_path / "e.fedrc"), "--executor", "ray"], stale_ray)
    _, err = proc.communicate(timeout=HANG)
    assert proc.returncode == 3 and "nosuch: no such file or folder" in err, err
    assert _sessions(stale_ray) == []
    logs = str(example_logs / "city-a")
    proc = _fedrc(["stats", logs, "--executor", "ray", "--no-cache", "--json"], stale_ray)
    out, err = proc.communicate(timeout=HANG)
    assert proc.returncode == 0, err
    assert len(_sessions(stale_ray)) == 1
    assert "GCS" not in err and "127.0.0.1:9" not in err
    here = _fedrc(["stats", logs, "--no-cache", "--json"]).communicate(timeout=HANG)[0]
    assert json.loads(out) == json.loads(here)


@needs_ray
def test_ctrl_c_while_ray_runs_is_one_line_and_an_end_by_sigint(
        tmp_path: Path, g0: Path, example_logs: Path, stale_ray: dict[str, str]) -> None:
    out = tmp_path / "e.fedrc"
    proc = _fedrc(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id",
                   "a", "--local-steps", "100000", "--executor", "ray", "--stats-cache",
                   str(tmp_path / "cache"), "--out", str(out)], stale_ray)
    _wait_for(proc, lambda: bool(_sessions(stale_ray)))
    code, err = _interrupt(proc)
    assert code == -signal.SIGINT, err
    assert err.strip().splitlines()[-1].startswith("interrupted: nothing written"), err
    assert not out.exists()
