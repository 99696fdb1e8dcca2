"""A fork server for kill tests: a process that has imported the tool once forks a child per
command and SIGKILLs it after a chosen delay, so kills land inside the command's own work
(not inside Python's and torch's start-up, which take longer than the work itself)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def serve() -> None:
    """One JSON request per stdin line: {"argv", "kill_after" (seconds or null)}."""
    import torch

    torch.set_num_threads(1)  # no thread pool to lose across fork
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # imports torch._dynamo (1.5 s)
    from fedrc_edge import ingest, merge  # noqa: F401 - imported once, before any fork
    from fedrc_edge.cli import main

    for line in sys.stdin:
        req = json.loads(line)
        t0 = time.perf_counter()
        pid = os.fork()
        if pid == 0:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.dup2(null, 2)
            os._exit(main(req["argv"]))
        killed, status = False, 0
        deadline = None if req["kill_after"] is None else t0 + req["kill_after"]
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if deadline is not None and time.perf_counter() >= deadline:
                os.kill(pid, signal.SIGKILL)
                _, status = os.waitpid(pid, 0)
                killed = True
                break
            time.sleep(0.0005)
        code = os.waitstatus_to_exitcode(status)
        sys.stdout.write(json.dumps({"killed": killed, "code": code,
                                     "seconds": time.perf_counter() - t0}) + "\n")
        sys.stdout.flush()


class ForkServer:
    """The test's side of the server."""

    def __init__(self) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from tests.killing import serve; serve()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)

    def run(self, argv: list[str], kill_after: float | None = None) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"argv": argv, "kill_after": kill_after}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, "fork server died"
        result: dict[str, Any] = json.loads(line)
        return result

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
