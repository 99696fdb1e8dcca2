"""Every round's step |G_r - G_(r-1)| of every run in a `fedrc simulate` folder, as a
multiple of FedAvg's in the same round and seed: the compounding of a server rule applied at
both tiers shows here.

    python experiments/step_sizes.py out/two-tiers
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from fedrc_edge.formats.checkpoint import load_all
from fedrc_edge.strategies import is_parameter


def step(run: Path, rnd: int = 1) -> float:
    """The L2 norm over parameters of G_rnd - G_{rnd-1}."""
    _, a = load_all(run / f"global-r{rnd - 1:03d}.fedrc")
    _, b = load_all(run / f"global-r{rnd:03d}.fedrc")
    return math.sqrt(sum(float(((b[k].double() - a[k].double()) ** 2).sum())
                         for k in a if is_parameter(k, a[k].is_floating_point())))


def main() -> None:
    out = Path(sys.argv[1])
    runs = sorted(p for p in out.iterdir() if (p / "global-r001.fedrc").is_file())
    rounds = min(len(list(r.glob("global-r*.fedrc"))) - 1 for r in runs)

    def seed(run: Path) -> str:
        return run.name.rsplit("-seed", 1)[1]

    base = {seed(r): [step(r, i) for i in range(1, rounds + 1)] for r in runs
            if r.name.startswith("fedavg-")}
    print(f"{'run':<28} |G_r - G_(r-1)| / FedAvg's, rounds 1..{rounds}")
    for r in runs:
        ratios = [step(r, i) / base[seed(r)][i - 1] for i in range(1, rounds + 1)]
        print(f"{r.name:<28} " + " ".join(f"{x:6.2f}" for x in ratios))


if __name__ == "__main__":
    main()
