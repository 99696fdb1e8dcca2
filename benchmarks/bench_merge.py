"""`merge` of N edge checkpoints of the ResNet-50 model vs reading and hashing the same files
(goal, issue 32: at most 1.2x at 8 edges; peak memory at most 2.5x one checkpoint, whatever N), each
merge in a fresh process as the command runs it, and ("warm") the same merge again in that
process, as `cloud run`, which runs for days, makes its next one. Merges:
plain; with --base (update screening reads the base and computes every edge's update
norm); signed edges checked against a roster, output signed; and the robust rules (with
--base), each also as a ratio to the plain merge of the same run: clip with no edge over
its bound (K = 3: one pass), clip with edges over it (K = 1: the pass is redone with the
scales), median, trimmed mean and Multi-Krum (a first pass for the distances);
``int8`` and ``topk`` (issue 46): edges stored by those codecs (k = 0.01), merged against
their base, as ratios to reading and hashing them with the base, to that and an output's
write and hash (the least such a merge does: its output is a whole float32 global), and to
the edges alone, and beside them a bare loop that does only their file work and sums, no
checks (``bare_merge.py``), its output hashed after the pass (as the format has it) and as
written; and ``cli``: the plain merge through ``fedrc merge`` in a fresh process,
whose difference from the in-process plain merge is the command's fixed cost (imports,
arguments, exit).

    python benchmarks/bench_merge.py [N ...] [--modes plain,clip,...] [--runs K]
    (default: 2 8, all modes, the best of 3 fresh processes each; this machine's runs vary
    by about 10%, so more runs give a steadier best). "paired": the median over the runs
    of each merge against the read+hash taken just before it (noise that comes in waves
    hits both sides of a pair alike); and each merge against read+hash plus writing and
    hashing one output of a checkpoint's size (the least a merge does: its output's hash can
    start only once every input's is known, for its header holds them)
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from bare_merge import bare_merge
from common import machine, read_and_hash

from fedrc_edge.codecs import parse_codec
from fedrc_edge.formats.checkpoint import FORMAT, VERSION, write_checkpoint
from fedrc_edge.formats.compressed import encode_update
from fedrc_edge.formats.provenance import provenance
from fedrc_edge.formats.signing import load_signing_key, new_key_pair
from fedrc_edge.models import build_model

CHILD = r"""
import sys, time, json
from pathlib import Path
from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.formats.signing import load_roster, load_signing_key
import fedrc_edge.formats.checkpoint, fedrc_edge.strategies, torch
def status_kb(key):  # VmHWM, unlike ru_maxrss, is not inherited from the parent at exec
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1])
mode, out, edges = sys.argv[1], sys.argv[2], sys.argv[3:]
from fedrc_edge.strategies.robust import make_robust
CODECS = ("int8", "topk")
ROBUST = {"clip": ("clip", {"clip_factor": 3.0}), "clip-bound": ("clip", {"clip_factor": 1.0}),
          "median": ("median", {}), "trimmed": ("trimmed-mean", {"trim_beta": 0.25}),
          "krum": ("multi-krum", {"krum_f": 1})}
opts = MergeOptions()
if mode == "screen" or mode in CODECS:
    opts = MergeOptions(base_path=Path(edges[0]).parent / "base.fedrc")
elif mode in ROBUST:
    opts = MergeOptions(base_path=Path(edges[0]).parent / "base.fedrc",
                        robust=make_robust(*ROBUST[mode]))
elif mode == "signed":
    keys = Path(edges[0]).parent / "keys"
    opts = MergeOptions(roster=load_roster(keys), sign_key=load_signing_key(keys / "cloud.key"))
before = status_kb("VmRSS")
t = time.perf_counter()
merge(edges, out, opts)
wall = time.perf_counter() - t
peak = status_kb("VmHWM")
Path(out).unlink()  # the same merge again: a long-running process's (cloud run's) next one
t = time.perf_counter()
merge(edges, out, opts)
warm = time.perf_counter() - t
print(json.dumps({"wall": wall, "warm": warm, "rss_before_kb": before, "peak_kb": peak}))
"""


ROBUST_MODES = ("clip", "clip-bound", "median", "trimmed", "krum")  # CHILD's ROBUST
CODEC_MODES = {"int8": "int8", "topk": "topk:k=0.01"}  # CHILD's CODECS: compressed edges
MODEL = {"name": "deeplabv3plus-resnet50", "num_classes": 19,
         "label_space": "cityscapes-trainid", "input_size": [512, 1024]}


def make_edges(root: Path, n: int, signed: bool, codec: str | None = None) -> list[Path]:
    """N edges (signed ones in ``root/signed``) and their base ``base.fedrc`` beside them;
    with ``codec``, each edge's update (a random one, 1% of the weights' scale) stored by
    it (formats/codecs.md)."""
    torch.manual_seed(0)
    model = build_model("deeplabv3plus-resnet50", 19)
    base = {k: v.detach().clone() for k, v in model.state_dict().items()}
    keys = root / "keys"
    if signed:
        keys.mkdir()
        new_key_pair(keys / "cloud")
    g = {"format": FORMAT, "version": VERSION, "kind": "global", "id": "cloud", "round": 0,
         "model": MODEL, "strategy": {"name": "fedrc", "weighting": "fedrc"}, "stats": None,
         "children": [], "base": None, "provenance": provenance({}, [], seed=0).to_json()}
    base_sha = write_checkpoint(root / "base.fedrc", g, base, force=True).sha256
    paths = []
    for i in range(n):
        tensors = {k: (v + 0.01 * (i + 1) if v.is_floating_point() else v)
                   for k, v in base.items()}
        extra: dict[str, object] = {}
        if codec is not None:
            c = parse_codec(codec)
            gen = torch.Generator().manual_seed(i)
            tensors = {k: (v + 0.01 * torch.randn(v.shape, generator=gen)
                           if v.is_floating_point() else v) for k, v in base.items()}
            tensors, _ = encode_update(c, tensors, base, {})
            extra["codec"] = c.record()
        stats = {"n": 100 + i, "mean": 90.0 + i, "var": 0.2 + 0.01 * i}
        header = {"format": FORMAT, "version": VERSION, "kind": "edge", "id": f"edge-{i}",
                  "round": 1, "model": MODEL,
                  "strategy": {"name": "fedrc", "weighting": "fedrc"}, "stats": stats,
                  "children": [{"id": f"veh-{i}", "kind": "vehicle", **stats, "frames": stats["n"],
                                "distance": 0.0, "weight": 1.0, "proportion": 1.0}],
                  "base": {"sha256": base_sha, "round": 0},
                  "provenance": provenance({}, [], seed=0).to_json(), **extra}
        key = None
        if signed:
            new_key_pair(keys / f"edge-{i}")
            key = load_signing_key(keys / f"edge-{i}.key")
        p = root / f"edge-{i}.fedrc"
        write_checkpoint(p, header, tensors, force=True, sign_key=key)
        paths.append(p)
    return paths


def write_and_hash(data: bytes, path: Path) -> float:
    """Writing one checkpoint's bytes (1 MiB writes, no fsync) and sha256-hashing the file:
    what a merge must do beyond its inputs, since its output's header, which the hash
    starts with, holds the inputs' digests."""
    t = time.perf_counter()
    view = memoryview(data)
    with open(path, "wb") as fh:
        for at in range(0, len(view), 1 << 20):
            fh.write(view[at:at + (1 << 20)])
    wall = time.perf_counter() - t + read_and_hash([path])
    path.unlink()
    return wall


def _bare(mode: str, edges: list[Path], base: Path, out: Path) -> tuple[float, float]:
    """The bare loop's seconds, its output hashed after the pass and as written; its
    output removed (its dirty pages are not the next merge's to write back)."""
    walls = []
    for output_hash in ("after", "during"):
        walls.append(bare_merge(mode, edges, base, out, output_hash))
        out.unlink()
    return walls[0], walls[1]


def main() -> None:
    args = sys.argv[1:]
    modes = ("plain", "screen", "signed", *ROBUST_MODES, *CODEC_MODES, "cli")
    if "--modes" in args:  # --modes plain,clip: a subset (plain first: the ratios' baseline)
        at = args.index("--modes")
        modes = tuple(args[at + 1].split(","))
        del args[at:at + 2]
    runs_each = 3
    if "--runs" in args:
        at = args.index("--runs")
        runs_each = int(args[at + 1])
        del args[at:at + 2]
    counts = [int(a) for a in args] or [2, 8]
    print(f"machine: {machine()}; best of {runs_each} runs each")
    with tempfile.TemporaryDirectory(dir=".") as tmp:
        plain, signed = Path(tmp) / "plain", Path(tmp) / "signed"
        plain.mkdir()
        signed.mkdir()
        edges = {"plain": make_edges(plain, max(counts), False),
                 "signed": make_edges(signed, max(counts), True)}
        for mode in ROBUST_MODES:
            edges[mode] = edges["plain"]
        for mode, codec in CODEC_MODES.items():
            if mode in modes:
                (Path(tmp) / mode).mkdir()
                edges[mode] = make_edges(Path(tmp) / mode, max(counts), False, codec)
        edges["screen"] = edges["cli"] = edges["plain"]
        os.sync()  # the edges' writeback would slow the first runs' writes
        size = edges["plain"][0].stat().st_size
        one = edges["plain"][0].read_bytes()
        print(f"one checkpoint: {size / 2**20:.1f} MiB (deeplabv3plus-resnet50, 19 classes)")
        for n in counts:
            plain_wall = plain_warm = None
            for mode in modes:
                if mode == "krum" and n < 4:  # Multi-Krum with f = 1 needs f + 3 edges
                    print(f"{n} edges, krum      : skipped (f = 1 needs at least 4 edges)")
                    continue
                sub = edges[mode][:n]
                read = sub + ([sub[0].parent / "base.fedrc"] if mode not in ("plain", "signed")
                              else [])
                read_and_hash(read)  # warm the page cache for both sides alike
                out = Path(tmp) / f"global-{n}-{mode}.fedrc"
                runs, reads, outputs, bare = [], [], [], []
                for _ in range(runs_each):  # each merge right after its own read+hash
                    out.unlink(missing_ok=True)
                    reads.append(read_and_hash(read))
                    outputs.append(write_and_hash(one, Path(tmp) / "floor.bin"))
                    if mode == "cli":
                        t = time.perf_counter()
                        subprocess.run([sys.executable, "-m", "fedrc_edge", "merge",
                                        *map(str, sub), "--out", str(out)],
                                       check=True, capture_output=True)
                        runs.append({"wall": time.perf_counter() - t, "rss_before_kb": 0,
                                     "peak_kb": 0})
                        continue
                    res = subprocess.run([sys.executable, "-c", CHILD, mode, str(out),
                                          *map(str, sub)],
                                         check=True, capture_output=True, text=True)
                    runs.append(json.loads(res.stdout))
                    if mode in CODEC_MODES:  # after the merge: its writes not the merge's
                        bare.append(_bare(mode, sub, read[-1], Path(tmp) / "bare.bin"))
                base = min(reads)
                floor = base + min(outputs)
                paired = statistics.median(x["wall"] / y for x, y in zip(runs, reads,
                                                                          strict=True))
                r = min(runs, key=lambda x: x["wall"])
                warm = min((x["warm"] for x in runs if "warm" in x), default=None)
                grown = (r["peak_kb"] - r["rss_before_kb"]) * 1024
                plain_wall = plain_wall or r["wall"]
                if mode in CODEC_MODES:
                    alone = read_and_hash(sub)
                    print(f"{n} edges, {mode:<10}: {sub[0].stat().st_size / 2**20:.1f} MiB an "
                          f"edge; read+hash of the edges {alone:6.2f} s, with the base they "
                          f"decode against {base:6.2f} s; merge {r['wall']:6.2f} s -> "
                          f"{r['wall'] / base:.2f}x (paired {paired:.2f}x; "
                          f"{r['wall'] / floor:.2f}x that and an output's write+hash), "
                          f"{r['wall'] / alone:.2f}x the edges alone; memory beyond the idle "
                          f"process {grown / 2**20:7.1f} MiB = {grown / size:.2f}x one float32 "
                          f"checkpoint; a bare loop (no checks) {min(bare)[0]:6.2f} s -> "
                          f"{min(bare)[0] / base:.2f}x, its output hashed as written "
                          f"{min(x[1] for x in bare):6.2f} s -> "
                          f"{min(x[1] for x in bare) / base:.2f}x")
                    continue
                if mode == "cli":
                    print(f"{n} edges, {mode:<10}: read+hash {base:6.2f} s, `fedrc merge` "
                          f"{r['wall']:6.2f} s -> {r['wall'] / base:.2f}x (paired "
                          f"{paired:.2f}x); its fixed cost "
                          f"(imports, arguments, exit) {r['wall'] - plain_wall:.2f} s beyond "
                          "the in-process plain merge")
                    continue
                plain_warm = plain_warm or warm
                assert warm is not None and plain_warm is not None
                print(f"{n} edges, {mode:<10}: read+hash {base:6.2f} s, merge {r['wall']:6.2f} s"
                      f" -> {r['wall'] / base:.2f}x (paired {paired:.2f}x; "
                      f"{r['wall'] / floor:.2f}x that and an output's write+hash), "
                      f"{r['wall'] / plain_wall:.2f}x the plain "
                      f"merge; warm {warm:6.2f} s -> {warm / base:.2f}x, "
                      f"{warm / plain_warm:.2f}x; memory beyond the idle process "
                      f"{grown / 2**20:7.1f} MiB = {grown / size:.2f}x one checkpoint")


if __name__ == "__main__":
    main()
