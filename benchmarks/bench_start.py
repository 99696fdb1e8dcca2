"""Start-up: `fedrc --version`, `fedrc --help` and `fedrc inspect CKPT` against a bare
`python -c "import torch"` and an empty interpreter, each the best of 7 runs, measured in
one run (targets, issue 49: `--version` at most 0.1x `import torch`, `inspect` at most
0.2x).

Every command runs as a user's would: with its bytecode cached. A pip-installed package has
it from the install; here the children run without PYTHONDONTWRITEBYTECODE (which this
workplace sets, and which would make every run compile fedrc_edge's modules from source,
about 0.1 s) and the best of 7 follows a first run that writes the cache.

    python benchmarks/bench_start.py
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import machine

ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def best(argv: list[str], repeat: int = 7) -> float:
    subprocess.run(argv, check=True, capture_output=True, env=ENV)  # writes the bytecode
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        subprocess.run(argv, check=True, capture_output=True, env=ENV)
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    print(f"machine: {machine()}")
    fedrc = [sys.executable, "-m", "fedrc_edge"]
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "g0.fedrc"
        subprocess.run([*fedrc, "init", "--model", "deeplabv3plus-tiny", "--label-space",
                        "camvid11", "--out", str(ckpt)], check=True, capture_output=True)
        empty = best([sys.executable, "-c", "pass"])
        torch = best([sys.executable, "-c", "import torch"])
        version = best([*fedrc, "--version"])
        helped = best([*fedrc, "--help"])
        inspect = best([*fedrc, "inspect", str(ckpt)])
    print(f"python -c pass            {empty:.3f} s")
    print(f'python -c "import torch"  {torch:.3f} s')
    print(f"fedrc --version           {version:.3f} s = {version / torch:.2f}x import torch "
          "(target 0.1x)")
    print(f"fedrc --help              {helped:.3f} s = {helped / torch:.2f}x import torch")
    print(f"fedrc inspect CKPT        {inspect:.3f} s = {inspect / torch:.2f}x import torch "
          "(target 0.2x)")


if __name__ == "__main__":
    main()
