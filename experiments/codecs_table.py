"""Issue 46's tables: each configuration's bytes per round (up, down, both, and the ratio
to the same algorithm under codec ``none``), rounds to target with censoring, bytes to
target, final mIoU and the worst city, from a ``fedrc simulate`` metrics.csv; with
``--choose``, the validation rule of docs/results/codecs.md applied; with ``--plot``, mIoU
against cumulative bytes as a PNG.

A configuration is a run label ``ALGORITHM [CODEC]`` (``fedrc [int8:block=256]``; no
bracket: codec ``none``). The target of an algorithm is 95% of the best of its ``none``
mean paper-mIoU curve within the horizon, held 3 rounds (the table's definition,
docs/results/camvid.md); a run that never holds it is censored ("> H"), and a
configuration's rounds (and bytes) to target are the median over its seeds with censored
runs counted as longest.

    python experiments/codecs_table.py out/camvid-codecs-validation/metrics.csv \
        --horizon 13 --choose
    python experiments/codecs_table.py out/camvid-codecs/metrics.csv --horizon 40 \
        --plot docs/results/codecs-bytes.png
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from dataclasses import dataclass

HOLD = 3
SHARE = 0.95
MIB = 2 ** 20
ORDER = ("none", "f16", "bf16", "int8", "topk")


def split(label: str) -> tuple[str, str]:
    """(algorithm, codec) of a run label."""
    if label.endswith("]") and " [" in label:
        algo, codec = label[:-1].split(" [", 1)
        return algo, codec
    return label, "none"


@dataclass
class Config:
    label: str
    curves: dict[int, dict[int, float]]  # seed -> round -> paper mIoU (whole set)
    cities: dict[str, dict[int, dict[int, float]]]  # city -> seed -> round -> mIoU
    moved: dict[int, dict[int, tuple[int, int]]]  # seed -> round -> (up, down)

    @property
    def algo(self) -> str:
        return split(self.label)[0]

    @property
    def codec(self) -> str:
        return split(self.label)[1]

    def per_round(self, horizon: int) -> tuple[float, float]:
        ups = [m[r][0] for m in self.moved.values() for r in m if r <= horizon]
        downs = [m[r][1] for m in self.moved.values() for r in m if r <= horizon]
        return statistics.mean(ups), statistics.mean(downs)


def read(path: str, horizon: int) -> dict[str, Config]:
    configs: dict[str, Config] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            if row["definition"] != "paper" or int(row["round"]) > horizon:
                continue
            c = configs.setdefault(row["strategy"], Config(row["strategy"], defaultdict(dict),
                                                           defaultdict(lambda: defaultdict(dict)),
                                                           defaultdict(dict)))
            seed, rnd, v = int(row["seed"]), int(row["round"]), float(row["mIoU"])
            if row["group"]:
                c.cities[row["group"]][seed][rnd] = v
            else:
                c.curves[seed][rnd] = v
                if row.get("bytes_up"):
                    c.moved[seed][rnd] = (int(row["bytes_up"]), int(row["bytes_down"]))
    for c in configs.values():  # only finished runs count
        done = {s for s, cur in c.curves.items() if max(cur) >= horizon}
        c.curves = {s: v for s, v in c.curves.items() if s in done}
        c.moved = {s: v for s, v in c.moved.items() if s in done}
        c.cities = {g: {s: v for s, v in by.items() if s in done} for g, by in c.cities.items()}
    return {k: c for k, c in configs.items() if c.curves}


def mean_curve(curves: dict[int, dict[int, float]]) -> dict[int, float]:
    rounds = set.intersection(*(set(c) for c in curves.values()))
    return {r: statistics.mean(c[r] for c in curves.values()) for r in sorted(rounds)}


def held(curve: dict[int, float], target: float, horizon: int) -> int | None:
    for r in range(1, horizon - HOLD + 2):
        if all(curve.get(r + i, -1.0) >= target for i in range(HOLD)):
            return r
    return None


def median_censored(values: list[int | None], longest: int) -> float | None:
    """The median with censored (None) values counted as longer than ``longest``; None when
    the median itself is censored."""
    m = statistics.median(longest + 1 if v is None else v for v in values)
    return None if m > longest else m


@dataclass
class Row:
    label: str
    seeds: int
    up: float
    down: float
    ratio: float | None
    rounds: float | None
    by_seed: dict[int, int | None]
    bytes_to: int | None
    bytes_all: int
    final: tuple[float, float]
    worst: tuple[str, float]


def rows(configs: dict[str, Config], horizon: int) -> list[Row]:
    out = []
    refs = {c.algo: c for c in configs.values() if c.codec == "none"}
    for c in sorted(configs.values(), key=lambda c: (c.algo, _codec_key(c.codec))):
        ref = refs.get(c.algo)
        target = SHARE * max(mean_curve(ref.curves).values()) if ref else None
        by_seed = {s: held(cur, target, horizon) if target is not None else None
                   for s, cur in sorted(c.curves.items())}
        up, down = c.per_round(horizon) if c.moved else (float("nan"), float("nan"))
        ratio = None
        if ref is not None and ref.moved and c.moved:
            ru, rd = ref.per_round(horizon)
            ratio = (ru + rd) / (up + down)
        totals = {s: [sum(sum(m[r]) for r in m if r <= k) for k in range(1, horizon + 1)]
                  for s, m in c.moved.items()}
        per_seed_bytes = [totals[s][r - 1] if r is not None else None
                          for s, r in by_seed.items() if s in totals]
        rounds = median_censored(list(by_seed.values()), horizon)
        bytes_to = None
        if per_seed_bytes and rounds is not None:
            # a censored run counts as all its rounds' bytes (the rule)
            bytes_to = int(statistics.median(
                totals[s][-1] if r is None else totals[s][r - 1]
                for s, r in by_seed.items() if s in totals))
        finals = [cur[horizon] for cur in c.curves.values()]
        cities = {g: statistics.mean(v[horizon] for v in by.values()) for g, by in c.cities.items()
                  if by}
        worst = min(cities.items(), key=lambda kv: kv[1]) if cities else ("", float("nan"))
        out.append(Row(c.label, len(c.curves), up, down, ratio, rounds, by_seed, bytes_to,
                       max((t[-1] for t in totals.values()), default=0),
                       (statistics.mean(finals), statistics.stdev(finals) if len(finals) > 1
                        else 0.0), worst))
    return out


def _codec_key(codec: str) -> tuple[int, float]:
    name = codec.split(":", 1)[0]
    k = 0.0
    if name == "topk":
        k = -float(codec.split("k=", 1)[1].split(",", 1)[0])
    return ORDER.index(name) if name in ORDER else len(ORDER), k


def fmt_rounds(r: float | None, horizon: int) -> str:
    return f"> {horizon}" if r is None else f"{r:g}"


def table(rs: list[Row], horizon: int) -> str:
    lines = ["| configuration | seeds | MiB up / round | MiB down / round | fewer bytes than "
             "none | rounds to target (each seed) | MiB to target | mIoU at round "
             f"{horizon} | worst city at round {horizon} |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        seeds = ", ".join(fmt_rounds(v, horizon) for v in r.by_seed.values())
        some = any(v is None for v in r.by_seed.values())  # a censored seed: a lower bound
        to = f"> {r.bytes_all / MIB:.1f}" if r.bytes_to is None else \
            f"{'≥ ' if some else ''}{r.bytes_to / MIB:.1f}"
        ratio = "" if r.ratio is None else f"{r.ratio:.2f}x"
        lines.append(f"| {r.label} | {r.seeds} | {r.up / MIB:.2f} | {r.down / MIB:.2f} | "
                     f"{ratio} | {'≥ ' if some and r.rounds is not None else ''}"
                     f"{fmt_rounds(r.rounds, horizon)} ({seeds}) | {to} | "
                     f"{r.final[0]:.2f} ± {r.final[1]:.2f} | {r.worst[0]} {r.worst[1]:.2f} |")
    return "\n".join(lines)


def city_table(configs: dict[str, Config], horizon: int) -> str:
    """Every city's paper mIoU at the horizon, the mean over seeds (the worst in bold)."""
    cities = sorted({g for c in configs.values() for g in c.cities})
    lines = ["| configuration | " + " | ".join(cities) + " |",
             "|---|" + "---|" * len(cities)]
    for c in sorted(configs.values(), key=lambda c: (c.algo, _codec_key(c.codec))):
        vals = {g: statistics.mean(v[horizon] for v in c.cities[g].values())
                for g in cities if c.cities.get(g)}
        low = min(vals.values()) if vals else None
        cells = [("**{:.2f}**" if vals.get(g) == low else "{:.2f}").format(vals[g])
                 if g in vals else "" for g in cities]
        lines.append(f"| {c.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def choose(rs: list[Row], horizon: int) -> str:
    """The rule of docs/results/codecs.md, applied."""
    ref = next(r for r in rs if split(r.label)[1] == "none")
    ref_rounds = ref.rounds if ref.rounds is not None else horizon + 1
    lines = [f"reference: {ref.label}, rounds to target {fmt_rounds(ref.rounds, horizon)}, "
             f"worst city {ref.worst[0]} {ref.worst[1]:.2f}"]
    eligible = []
    for r in rs:
        rounds = r.rounds if r.rounds is not None else horizon + 1
        ok_rounds = rounds <= ref_rounds + 1
        ok_city = r.worst[1] >= ref.worst[1] - 0.5
        lines.append(f"- {r.label}: rounds {fmt_rounds(r.rounds, horizon)} "
                     f"({'within' if ok_rounds else 'NOT within'} one of none's), worst city "
                     f"{r.worst[1]:.2f} ({'ok' if ok_city else 'below none by more than 0.5'})"
                     f", bytes to target "
                     f"{'censored' if r.bytes_to is None else f'{r.bytes_to / MIB:.1f} MiB'}")
        if ok_rounds and ok_city and r.bytes_to is not None:
            eligible.append(r)
    best = min(eligible, key=lambda r: (r.bytes_to, r.rounds, _codec_key(split(r.label)[1])))
    lines.append(f"default codec: {split(best.label)[1]} ({best.bytes_to / MIB:.1f} MiB to "
                 "target)")
    topk = [r for r in rs if split(r.label)[1].startswith("topk") and r.rounds is not None
            and r.rounds <= ref_rounds + 2]
    if topk:
        small = min(topk, key=lambda r: float(split(r.label)[1].split("k=")[1].split(",")[0]))
        lines.append(f"default k of topk: {split(small.label)[1]} (rounds to target "
                     f"{small.rounds}, within two of none's {fmt_rounds(ref.rounds, horizon)})")
    else:
        lines.append("default k of topk: none of the k tried keeps rounds to target within "
                     "two of none's")
    return "\n".join(lines)


def plot(configs: dict[str, Config], horizon: int, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos = sorted({c.algo for c in configs.values()})
    fig, axes = plt.subplots(1, len(algos), figsize=(6 * len(algos), 4.2), squeeze=False)
    for ax, algo in zip(axes[0], algos, strict=True):
        for c in sorted((c for c in configs.values() if c.algo == algo),
                        key=lambda c: _codec_key(c.codec)):
            if not c.moved:
                continue
            curve = mean_curve(c.curves)
            seeds = list(c.moved)
            cum, xs = 0.0, []
            for r in sorted(curve):
                cum += statistics.mean(sum(c.moved[s][r]) for s in seeds) / 2 ** 30
                xs.append(cum)
            ax.plot(xs, [curve[r] for r in sorted(curve)], label=c.codec, marker=".",
                    markersize=3)
        ax.set_xscale("log")
        ax.set_xlabel("cumulative bytes moved, up + down, all edges (GiB, log scale)")
        ax.set_ylabel("paper mIoU on the test frames (%), mean over seeds")
        ax.set_title(f"{algo}: mIoU against bytes, {horizon} rounds")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("metrics")
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--choose", action="store_true", help="apply the validation rule")
    ap.add_argument("--plot", help="write mIoU against cumulative bytes here (PNG)")
    a = ap.parse_args()
    configs = read(a.metrics, a.horizon)
    rs = rows(configs, a.horizon)
    print(table(rs, a.horizon))
    print()
    print(city_table(configs, a.horizon))
    if a.choose:
        print()
        print(choose(rs, a.horizon))
    if a.plot:
        plot(configs, a.horizon, a.plot)
        print(f"\nwrote {a.plot}")


if __name__ == "__main__":
    main()
