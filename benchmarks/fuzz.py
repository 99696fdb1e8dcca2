"""A long fuzz campaign over mutated vehicle logs and checkpoints (tests/fuzzing.py): every
input must end in exit 0 or exit 3 within the time limit, in a worker process under a 4 GiB
address-space limit. Prints the counts; exits 1 if any input failed.

    python benchmarks/fuzz.py [INPUTS] [SEED]      (default: 10000 inputs, seed 0)
"""

from __future__ import annotations

import json
import random
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import machine  # noqa: E402

from tests.fuzzing import Campaign, Worker, build_corpus, run_one  # noqa: E402


def main() -> None:
    inputs = int(sys.argv[1]) if len(sys.argv) > 1 else 10_000
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    print(f"machine: {machine()}")
    rng = random.Random(seed)
    campaign = Campaign()
    worker = Worker(timeout=120)
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            corpus = build_corpus(Path(tmp))
            mutated = 0
            while mutated < inputs:
                run_one(worker, corpus, campaign, rng)
                mutated += 1
                if mutated % 1000 == 0:
                    print(f"  {mutated} inputs, {campaign.inputs} runs, exit codes "
                          f"{campaign.codes}, {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        worker.close()
    print(f"inputs {inputs} (runs {campaign.inputs}): " + ", ".join(
        f"exit {k}: {v}" for k, v in sorted(campaign.codes.items())))
    print(f"peak RSS of the worker {campaign.peak_rss_kb / 1024:.0f} MiB; slowest run "
          f"{campaign.slowest:.2f} s; {time.perf_counter() - t0:.0f} s in all")
    for f in campaign.failures[:20]:
        print("FAILED", json.dumps(f))
    sys.exit(1 if campaign.failures else 0)


if __name__ == "__main__":
    main()
