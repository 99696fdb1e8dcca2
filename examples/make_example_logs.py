"""Regenerate the bundled example logs (two cities x two vehicles, plus a test folder).

    python examples/make_example_logs.py [--out fedrc_edge/data/example_logs] [--force]

They are written by the library's own vehicle-log writer (ROS 2 sensor_msgs in MCAP), from
procedural street scenes with exact camvid11 labels; city-b is a dusk city.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fedrc_edge.experiments.synthetic import write_example_logs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "fedrc_edge" /
                                         "data" / "example_logs"))
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    for p in write_example_logs(args.out, force=args.force):
        print(p)


if __name__ == "__main__":
    main()
