"""A real S3 server on localhost for the object-store tests and benchmarks: moto's standalone
server (``moto[server]``) in its own process, spoken to over HTTP by s3fs and boto3 exactly
as a remote store would be (no client is mocked)."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "fedrc-test", "AWS_SECRET_ACCESS_KEY": "fedrc-test",
               "AWS_DEFAULT_REGION": "us-east-1"}


@dataclass(frozen=True)
class S3Server:
    endpoint: str
    pid: int

    def cpu_seconds(self) -> float:
        """CPU time the server process has used so far (user + system)."""
        fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def client(self) -> Any:
        """An independent client (boto3) to set up and check what the tool wrote."""
        import boto3

        return boto3.client("s3", endpoint_url=self.endpoint, region_name="us-east-1",
                            aws_access_key_id=CREDENTIALS["AWS_ACCESS_KEY_ID"],
                            aws_secret_access_key=CREDENTIALS["AWS_SECRET_ACCESS_KEY"])

    def upload_tree(self, local: Path, bucket: str, prefix: str) -> None:
        """Every file under ``local`` to ``s3://bucket/prefix/...`` (boto3, not the tool)."""
        c = self.client()
        for p in sorted(local.rglob("*")):
            if p.is_file():
                c.upload_file(str(p), bucket, f"{prefix}/{p.relative_to(local).as_posix()}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def requests_in(log: Path) -> list[str]:
    """The HTTP requests the server logged (one werkzeug line each: METHOD PATH), in order."""
    out = []
    text = re.sub(r"\x1b\[[0-9;]*m", "", log.read_text(errors="replace"))  # werkzeug's colours
    for line in text.splitlines():
        _, quote, rest = line.partition('"')
        method = rest.split(" ", 1)[0]
        if quote and method in ("GET", "HEAD", "PUT", "POST", "DELETE"):
            out.append(" ".join(rest.split(" ")[:2]))
    return [r for r in out if not r.split(" ")[1].startswith("/moto-api")]


@contextmanager
def s3_server(log: Path | None = None) -> Iterator[S3Server]:
    """Start the server, wait until it answers, stop it at the end; with ``log``, its
    request log goes there (``requests_in`` reads it)."""
    port = _free_port()
    sink = open(log, "w") if log is not None else subprocess.DEVNULL  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=subprocess.DEVNULL, stderr=sink,
                            env={**os.environ, **CREDENTIALS})
    endpoint = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=1).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("moto's S3 server did not start") from None
                time.sleep(0.1)
        yield S3Server(endpoint, proc.pid)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        if log is not None:
            sink.close()  # type: ignore[union-attr]
