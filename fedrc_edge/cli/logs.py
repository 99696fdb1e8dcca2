"""Logs and datasets: `stats` (a fleet's Gaussians and damage) and `import` (a public
dataset as vehicle logs)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..errors import FedrcError, UsageError
from ..files import storage
from ..files.storage import PathOrURL
from .common import (
    LOC,
    LOCAL,
    LOCALS,
    LOCS,
    ConfigOpt,
    ExecutorOpt,
    ForceOpt,
    ImageTopicOpt,
    JsonOpt,
    LabelSpaceOpt,
    MaskTopicOpt,
    MaxChunkOpt,
    MaxPixelsOpt,
    RayAddressOpt,
    decode_limits,
    emit,
    known_name,
    topics,
)

VAR_NOTE = ("(var is the paper's delta^2: the variance of the mean of a node's images, "
            "sum(n_k^2 delta_k^2)/n^2, so it falls as a node pools more images and can lie "
            "below every child's)")


def stats(
    logdirs: Annotated[list[PathOrURL], typer.Argument(
        **LOCS, help="Log folders (one subfolder a vehicle).")],
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    workers: Annotated[int, typer.Option(help="Processes decoding logs in parallel.")] = 1,
    cache_dir: Annotated[
        PathOrURL | None, typer.Option(**LOC,
                                       help="Statistics cache (default ~/.cache/fedrc-edge).")
    ] = None,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Decode every log.")] = False,
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Gaussian statistics of each vehicle's labelled frames and the FedRC weights an edge
    would use, with every file's damage (truncation, lost chunks, skipped frames)."""
    from ..edge.executors import make_executor
    from ..maths.labels import SPACES
    from ..runtime.progress import progress
    from ..vehicle_logs.fleet import ReadOptions, default_cache_dir, find_logs, fleet_stats

    known_name("label space", label_space, SPACES)
    if workers < 1:
        raise UsageError("--workers must be at least 1")
    opts = ReadOptions(topics(image_topic, mask_topic), label_space,
                       None if no_cache else (cache_dir or default_cache_dir()), workers,
                       decode_limits(max_pixels, max_chunk_bytes))
    total = len(find_logs(logdirs))
    ex = make_executor(executor, ray_address)
    try:
        with progress("fedrc stats", not as_json) as sink:
            sink.phase("statistics", total, "logs")
            fs = fleet_stats(logdirs, opts, progress=lambda f: sink.advance(
                1, storage.name(f.path)), executor=ex)
    finally:
        ex.close()
    doc = fs.to_json()
    lines = [f"{'vehicle':<16} {'n':>6} {'mean':>9} {'var':>9} {'distance':>10} {'weight':>8} "
             f"{'proportion':>10} {'skipped':>7} {'unlabeled':>9}"]
    for v in doc["vehicles"]:
        lines.append(f"{v['id']:<16} {v['n']:>6} {v['mean']:>9.4f} {v['var']:>9.4f} "
                     f"{v['distance']:>10.3e} {v['weight']:>8.4f} {v['proportion']:>10.4f} "
                     f"{v['skipped']:>7} {v['unlabeled']:>9}")
    e = doc["edge"]
    lines.append(f"edge: n={e['n']} mean={e['mean']:.4f} var={e['var']:.4f}")
    lines.append(VAR_NOTE)
    for v in doc["vehicles"]:
        for f in v["files"]:
            for d in f["damage"]:
                lines.append(f"damage: {f['path']} at byte {d['offset']}: {d['what']}")
            if f["skipped"]:
                why = "; ".join(f"{n}x {r}" for r, n in f["skip_reasons"].items())
                lines.append(f"skipped: {f['path']}: {f['skipped']} undecodable frames"
                             + (f" ({why})" if why else ""))
            if f["outside_labels"]:
                lines.append(f"labels: {f['path']}: {f['outside_labels']} mask pixels outside "
                             "the label space (ignored)")
    emit(doc, as_json, "\n".join(lines))


def import_(
    dataset: Annotated[str, typer.Argument(help="camvid | cityscapes | carla")],
    src: Annotated[Path, typer.Argument(**LOCALS, help="The dataset's folder, in its released "
                                                      "layout.")],
    out: Annotated[Path, typer.Option("--out", **LOCAL, help="Folder for the vehicle logs.")],
    partition: Annotated[
        Path | None, typer.Option(**LOCAL, help="TOML partition overriding the default one.")
    ] = None,
    val_frames: Annotated[int | None, typer.Option(
        help="camvid: also hold this many training frames out as a validation split, "
             "stratified over the sequences like the test frames, into val/ (one subfolder "
             "a sequence); the test frames stay the same.")] = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Turn a public dataset into vehicle logs: one folder per edge (city), one subfolder per
    vehicle, plus a held-out test folder (and, with --val-frames, a validation folder);
    image bytes are carried over unchanged."""
    from ..importers.camvid import import_camvid
    from ..importers.carla import import_carla
    from ..importers.cityscapes import import_cityscapes

    importers = {"camvid": import_camvid, "cityscapes": import_cityscapes,
                 "carla": import_carla}
    if dataset not in importers:
        raise UsageError(f"unknown dataset {dataset!r}; choose camvid, cityscapes or carla")
    if partition is not None:  # a misspelt key is found before any frame is read
        from ..importers import read_partition_file

        read_partition_file(partition)
    if val_frames is not None and (dataset != "camvid" or val_frames < 0):
        raise UsageError("--val-frames takes a count of 0 or more, for camvid")
    if not src.is_dir():
        raise FedrcError(f"{src}: no such folder")
    doc = import_camvid(src, out, partition, force, val_frames) if dataset == "camvid" \
        else importers[dataset](src, out, partition, force)
    lines = [f"imported {doc['frames']} frames into {out}"]
    for edge, vs in doc["edges"].items():
        lines.append(f"  edge {edge}: " + ", ".join(f"{v} ({n})" for v, n in vs.items()))
    lines.append("  test: " + ", ".join(f"{g} ({n})" for g, n in doc["test"].items()))
    if "val" in doc:
        lines.append("  val: " + ", ".join(f"{g} ({n})" for g, n in doc["val"].items()))
    emit(doc, as_json, "\n".join(lines))
