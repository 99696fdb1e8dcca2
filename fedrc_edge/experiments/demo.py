"""`fedrc demo`: the whole loop on the bundled example logs, through the same library code
as `init`, `ingest`, `merge` and `evaluate`."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

from ..applications.evaluation import evaluate
from ..cloud.cloud_round import merge
from ..cloud.first_global import init_global
from ..edge.edge_round import IngestOptions
from ..edge.edge_round import ingest as run_ingest
from ..edge.training import TrainConfig
from ..maths.metrics import HEADLINE
from ..strategies import make_strategy
from ..vehicle_logs.fleet import ReadOptions

CITIES = ("city-a", "city-b")


def example_logs() -> Path:
    """The bundled example logs (installed with the package)."""
    return Path(str(resources.files("fedrc_edge").joinpath("data/example_logs")))


def run_demo(out: Path | None, rounds: int = 2, say: Callable[[str], None] = print,
             device: str = "auto") -> dict[str, Any]:
    root = Path(tempfile.mkdtemp(prefix="fedrc-demo-")) if out is None else out
    root.mkdir(parents=True, exist_ok=True)
    logs = example_logs()
    t0 = time.perf_counter()
    say(f"demo folder: {root}")
    say(f"example logs: {logs} (2 cities x 2 vehicles, camvid11 labels)")
    g = root / "global-r0.fedrc"
    init_global(g, "deeplabv3plus-tiny", "camvid11", make_strategy("fedrc"), (64, 96), seed=0)
    say(f"init    -> {g.name} (deeplabv3plus-tiny, strategy fedrc)")
    cfg = TrainConfig(batch_size=8, lr=1e-3, local_epochs=3, flip=True)  # size: the base's
    history = []
    for r in range(1, rounds + 1):
        edges = []
        for city in CITIES:
            e = root / f"edge-{city}-r{r}.fedrc"
            opts = IngestOptions(city, cfg, edge_rounds=1, seed=r, device=device,
                                 read=ReadOptions(cache_dir=root / "stats-cache"))
            res = run_ingest([logs / city], g, e, opts)
            kids = ", ".join(f"{c.id} w={c.weight:.3f} (prop {c.proportion:.3f})"
                             for c in res.header.children)
            say(f"round {r}: ingest {city} -> {e.name}: {kids}")
            edges.append(e)
        nxt = root / f"global-r{r}.fedrc"
        merged = merge(edges, nxt)
        kids = ", ".join(f"{c.id} w={c.weight:.3f} (prop {c.proportion:.3f})"
                         for c in merged.header.children)
        say(f"round {r}: merge -> {nxt.name}: {kids}")
        g = nxt
        ev = evaluate(g, [logs / "test"], device=device)
        p, d = ev["paper"], ev["dataset"]
        say(f"round {r}: evaluate on {ev['frames']} test frames: mIoU {p['mIoU']:.2f} "
            f"(dataset-level {d['mIoU']:.2f}), mF1 {p['mF1']:.2f}")
        history.append({"round": r, "global": str(g), "paper": {k: p[k] for k in HEADLINE},
                        "dataset": {k: d[k] for k in HEADLINE}})
    secs = time.perf_counter() - t0
    say(f"done in {secs:.1f} s; inspect a checkpoint with: fedrc inspect {g}")
    return {"folder": str(root), "rounds": history, "seconds": secs}
