"""From log folders to FedRC statistics: discovery, per-file statistics (cached by content),
vehicle grouping, and the edge's weights over its vehicles."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np

from ..errors import FedrcError
from ..files import storage
from ..files.guards import check_distinct_logs, check_log_folders
from ..files.storage import Location, location
from ..maths.labels import SPACES, LabelSpace, raw_histogram
from ..maths.labels import label_space as get_space
from ..maths.resizing import resize_image, resize_mask
from ..maths.stats import Gaussian, GaussianDoc, image_moments, image_sums, vehicle_gaussian
from ..maths.weights import ChildWeights, child_weights
from ..runtime.work import Mapper, Processes, Serial
from .limits import DEFAULT_LIMITS, DecodeLimits
from .reader import DEFAULT_TOPICS, Topics, VehicleLog

MAX_CACHE_ENTRY = 64 << 20  # a cache entry holds two numbers a frame and a short report
CACHE_VERSION = 2  # 2: raw 256-bin mask histograms instead of train-id counts


@dataclass(frozen=True)
class LogFile:
    path: Location  # a local path or an object's URL
    folder_vehicle: str  # the first folder under the ingested folder (fallback id)


@dataclass(frozen=True)
class ReadOptions:
    topics: Topics = DEFAULT_TOPICS
    label_space: str | None = None  # overrides the logs' own metadata
    cache_dir: Location | None = None  # a local folder or a URL prefix
    workers: int = 1
    limits: DecodeLimits = DEFAULT_LIMITS
    decode_threads: int | None = None  # threads decoding each log; None: the cores per worker

    def threads(self) -> int:
        """Decoding threads per log: as given, or the machine's cores shared by the worker
        processes."""
        if self.decode_threads is not None:
            return max(1, self.decode_threads)
        return max(1, (os.cpu_count() or 1) // max(1, self.workers))


@dataclass(frozen=True)
class KeepFrames:
    """Keep the statistics pass's frames, resized to ``size`` (H, W), so that training need
    not decode them again; a file of more than ``max_frames`` labelled frames is not kept
    (nor, per vehicle, any file past that many frames in all)."""

    size: tuple[int, int]
    max_frames: int


@dataclass
class KeptFrames:
    """One file's labelled frames at the training size: RGB images and raw mask values,
    read with masks from the red channel or not (``red``)."""

    images: list[np.ndarray]
    masks: list[np.ndarray]
    red: bool


@dataclass
class FileStats:
    path: str
    sha256: str
    bytes: int
    moments: list[tuple[float, float]]  # (mu_i, delta^2_i) of each labelled frame
    mask_values: list[int]  # histogram of raw mask values 0..255, whatever the label space
    report: dict[str, Any]
    from_cache: bool = False
    kept: KeptFrames | None = None  # with KeepFrames and no cache hit: its frames, resized

    def class_pixels(self, space: LabelSpace) -> list[int]:
        """Train-id pixel counts (0..C-1) of this file's masks read in ``space``."""
        train, _ = space.train_histogram(np.asarray(self.mask_values, dtype=np.int64))
        return [int(v) for v in train]

    @property
    def vehicle_id(self) -> str | None:
        vid = self.report.get("vehicle_id")
        return str(vid) if vid else None


@dataclass
class VehicleStats:
    id: str
    gaussian: Gaussian
    files: list[FileStats]
    label_space: str | None

    @property
    def skipped(self) -> int:
        return sum(int(f.report["skipped"]) for f in self.files)

    def class_pixels(self) -> list[int]:
        """Train-id pixel counts over all the vehicle's files, read in the vehicle's label
        space (known only once every file is read: a drive without the fedrc metadata
        record takes its vehicle's space); empty when the space is unknown."""
        if self.label_space is None:
            return []
        raw = np.asarray([f.mask_values for f in self.files], dtype=np.int64).sum(axis=0)
        train, _ = get_space(self.label_space).train_histogram(raw)
        return [int(v) for v in train]

    @property
    def unlabeled(self) -> int:
        return sum(int(f.report["unlabeled"]) for f in self.files)


@dataclass
class FleetStats:
    vehicles: list[VehicleStats]
    weights: ChildWeights
    files: list[FileStats] = field(default_factory=list)

    @property
    def edge(self) -> Gaussian:
        return self.weights.parent

    def to_json(self) -> FleetDoc:
        w = self.weights
        g = self.edge
        return FleetDoc(
            edge=g.to_json(),
            vehicles=[
                VehicleDoc(
                    n=v.gaussian.n, mean=v.gaussian.mean, var=v.gaussian.var, id=v.id,
                    distance=d, weight=fw, proportion=pw, label_space=v.label_space,
                    frames=v.gaussian.n, skipped=v.skipped, unlabeled=v.unlabeled,
                    files=[file_record(f) for f in v.files])
                for v, d, fw, pw in zip(self.vehicles, w.distances, w.fedrc, w.proportion,
                                        strict=True)])


class FileDoc(TypedDict):
    """One log of a vehicle in `fedrc stats --json`: what was read and what was damaged."""

    path: str
    sha256: str
    bytes: int
    frames: int
    skipped: int
    skip_reasons: dict[str, int]
    unlabeled: int
    outside_labels: int
    complete: bool
    chunks_lost: int
    damage: list[dict[str, object]]
    # messages dropped for want of their channel (a lost chunk defined it); only when any
    unknown_channel: NotRequired[int]


class VehicleDoc(GaussianDoc):
    """One vehicle in `fedrc stats --json`: its Gaussian, weights and logs."""

    id: str
    distance: float
    weight: float
    proportion: float
    label_space: str | None
    frames: int
    skipped: int
    unlabeled: int
    files: list[FileDoc]


class FleetDoc(TypedDict):
    """`fedrc stats --json`: the edge's Gaussian and its vehicles'."""

    edge: GaussianDoc
    vehicles: list[VehicleDoc]


def file_record(f: FileStats) -> FileDoc:
    r = f.report
    doc = FileDoc(path=f.path, sha256=f.sha256, bytes=f.bytes, frames=r["pairs"],
                  skipped=r["skipped"], skip_reasons=r.get("skip_reasons", {}),
                  unlabeled=r["unlabeled"], outside_labels=r["outside_labels"],
                  complete=r["complete"], chunks_lost=r["chunks_lost"], damage=r["damage"])
    if r.get("unknown_channel"):
        doc["unknown_channel"] = int(r["unknown_channel"])
    return doc


def find_logs(dirs: Sequence[str | Path]) -> list[LogFile]:
    """Every .mcap under the folders (rosbag2 bag folders included), in sorted order.
    Symlinked folders are followed (a folder reached twice is read once)."""
    out: list[LogFile] = []
    for d in dirs:
        loc = location(d)
        root = storage.local_path(loc)
        if root is None:
            out += _remote_logs(str(loc))
            continue
        if root.is_file():
            out.append(LogFile(root, root.parent.name or root.stem))
            continue
        if not root.is_dir():
            raise FedrcError(f"{root}: no such folder")
        for p in _walk_logs(root):
            rel = p.relative_to(root)
            out.append(LogFile(p, rel.parts[0] if len(rel.parts) > 1 else p.stem))
    if not out:
        raise FedrcError(f"no .mcap logs under {', '.join(str(d) for d in dirs)} (a log "
                         "folder holds one subfolder per vehicle: LOGDIR/VEHICLE/DRIVE.mcap)")
    return out


def _remote_logs(root: str) -> list[LogFile]:
    """The logs under a URL: the object itself, or every .mcap under the prefix (the first
    folder under it names the vehicle, as for local folders)."""
    found = storage.find(root, ".mcap")  # one listing; an object itself lists nothing
    if not found and storage.is_file(root):
        return [LogFile(root, storage.name(storage.parent(root)) or "vehicle")]
    if not found and not storage.is_dir(root):
        raise FedrcError(f"{root}: no such folder")
    out = []
    for found_loc in found:
        url = str(found_loc)
        parts = url[len(root.rstrip("/")) + 1:].split("/")
        out.append(LogFile(url, parts[0] if len(parts) > 1 else parts[0][: -len(".mcap")]))
    return out


def _walk_logs(root: Path) -> list[Path]:
    found: list[Path] = []
    seen: set[str] = set()
    for folder, subdirs, names in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:
            subdirs[:] = []  # a link back up the tree, or two links to one folder
            continue
        seen.add(real)
        subdirs.sort()
        found += [Path(folder) / n for n in names
                  if n.endswith(".mcap") and (Path(folder) / n).is_file()]
    return sorted(found)


def _cache_key(sha: str, opts: ReadOptions) -> str:
    lim = opts.limits
    spec = json.dumps([CACHE_VERSION, sha, opts.topics.image, opts.topics.mask,
                       opts.label_space, lim.max_chunk_bytes, lim.max_chunk_records,
                       lim.max_pixels])
    return hashlib.sha256(spec.encode()).hexdigest()


def default_cache_dir() -> Path:
    env = os.environ.get("FEDRC_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fedrc-edge" / "stats"


def _frame_stats(image: np.ndarray, mask: np.ndarray
                 ) -> tuple[tuple[float, float], np.ndarray]:
    return image_moments(image_sums(image)), raw_histogram(mask)


def compute_file_stats(path: Location, opts: ReadOptions, sha: str | None = None,
                       keep: KeepFrames | None = None) -> FileStats:
    """Decode every labelled frame of one log once: moments, class histogram, losses; with
    ``keep``, the frames resized for training as well (the same decode)."""
    digest = hashlib.sha256() if sha is None else None  # hashed by the decoding pass
    # statistics do not depend on the channel order; kept frames must be RGB. Without
    # --label-space, the log's own record says whether masks are in the red channel.
    log = VehicleLog(path, opts.topics, red_channel_masks=_red_channel(opts.label_space)
                     if opts.label_space else _red_channel, rgb=keep is not None,
                     limits=opts.limits, digest=digest)
    moments: list[tuple[float, float]] = []
    raw = np.zeros(256, dtype=np.int64)
    kept = KeptFrames([], [], False) if keep is not None else None
    # Frames decode on a pool of threads and the per-frame sums run on a helper thread
    # (OpenCV releases the GIL); at most a few decoded frames wait, so memory stays bounded.
    threads = opts.threads()
    with ThreadPoolExecutor(max_workers=1) as helper, ThreadPoolExecutor(threads) as decoders:
        queue: list[Future[tuple[tuple[float, float], np.ndarray]]] = []
        for frame in log.frames(decoders if threads > 1 else None, depth=2 * threads):
            queue.append(helper.submit(_frame_stats, frame.image, frame.mask))
            if kept is not None and keep is not None:
                if len(kept.images) < keep.max_frames:
                    kept.images.append(resize_image(frame.image, keep.size))
                    kept.masks.append(resize_mask(frame.mask, keep.size))
                else:  # too many to keep: training decodes this file itself
                    kept = None
            while len(queue) > 3 or (queue and queue[0].done()):
                m, h = queue.pop(0).result()
                moments.append(m)
                raw += h
        for fut in queue:
            m, h = fut.result()
            moments.append(m)
            raw += h
    space_name = opts.label_space or log.declared_space()
    space = get_space(space_name) if space_name in SPACES else None
    if kept is not None:
        kept.red = log.red
    rep = log.report
    if opts.label_space:
        rep.label_space = opts.label_space
    if space is not None:
        _, rep.outside_labels = space.train_histogram(raw)
    if digest is not None:
        sha = digest.hexdigest()
    assert sha is not None
    return FileStats(str(path), sha, log.scan.size, moments, [int(v) for v in raw],
                     rep.to_json(), kept=kept)


def _red_channel(space_name: str | None) -> bool:
    """Whether masks of that label space are stored in the red channel."""
    return bool(space_name in SPACES and get_space(space_name or "").red_channel)


def _size(path: Location) -> int:
    found = storage.info(path)
    if found is None:
        raise FedrcError(f"{path}: no such file")
    return found.size


def file_stats(path: Location, opts: ReadOptions, keep: KeepFrames | None = None
               ) -> FileStats:
    """Cached by the file's sha256: an unchanged log is never decoded twice (a cache hit
    keeps no frames: training decodes them, once). A remote log's sha256 is itself
    remembered by its ETag and size, so an unchanged object is not even read again."""
    if opts.cache_dir is None:
        return compute_file_stats(path, opts, keep=keep)
    cache = location(opts.cache_dir)
    found = storage.info(path)
    if found is None:
        raise FedrcError(f"{path}: no such file")
    tag = _tag_entry(cache, path, found)
    if tag is not None:
        sha = _cached_sha(tag)
        if sha is None:  # an object not seen before: one read decodes and hashes it
            fs = compute_file_stats(path, opts, None, keep)
            _store(cache, fs, opts)
            now = storage.info(path)
            if now is not None and now.etag == found.etag:  # not replaced meanwhile
                storage.ensure_folder(storage.parent(tag))  # a local cache, remote logs
                storage.write_bytes(tag, json.dumps({"sha256": fs.sha256}).encode(),
                                    force=True)
            return fs
    else:
        sha = storage.sha256(path)  # local: reading the page cache beats decoding
    hit = _cached_stats(storage.join(cache, f"{_cache_key(sha, opts)}.json"), path, sha,
                        found.size)
    if hit is not None:
        return hit
    fs = compute_file_stats(path, opts, sha, keep)
    _store(cache, fs, opts)
    return fs


def _store(cache: Location, fs: FileStats, opts: ReadOptions) -> None:
    storage.ensure_folder(cache)
    doc = {"moments": fs.moments, "mask_values": fs.mask_values, "report": fs.report}
    storage.write_bytes(storage.join(cache, f"{_cache_key(fs.sha256, opts)}.json"),
                        json.dumps(doc).encode(), force=True)


def _tag_entry(cache: Location, path: Location, found: storage.ObjectInfo) -> Location | None:
    """Where a remote object's sha256 is remembered: keyed by its ETag and size (None for
    local files, which are hashed: reading the page cache is cheaper than trusting
    mtimes)."""
    if not isinstance(location(path), str) or found.etag is None:
        return None
    key = hashlib.sha256(json.dumps([CACHE_VERSION, found.etag, found.size]).encode())
    return storage.join(cache, "etags", f"{key.hexdigest()}.json")


def _cached_sha(tag: Location) -> str | None:
    try:
        doc = json.loads(storage.read_bytes(tag, MAX_CACHE_ENTRY))
        sha = str(doc["sha256"])
    except (FedrcError, OSError, ValueError, KeyError, TypeError):
        return None
    return sha if len(sha) == 64 else None


def _cached_stats(entry: Location, path: Location, sha: str, size: int) -> FileStats | None:
    """A cache entry's statistics, or None when there is none (a missing or damaged entry
    counts as none and is recomputed)."""
    try:
        obj = json.loads(storage.read_bytes(entry, MAX_CACHE_ENTRY))
        return FileStats(str(path), sha, size,
                         [(float(a), float(b)) for a, b in obj["moments"]],
                         [int(v) for v in obj["mask_values"]],
                         {**obj["report"], "path": str(path)}, from_cache=True)
    except (FedrcError, OSError, ValueError, KeyError, TypeError):
        return None


def _one(args: tuple[Location, ReadOptions, KeepFrames | None]) -> FileStats:
    return file_stats(*args)


def _bound_kept(files: list[FileStats], max_frames: int) -> None:
    """A vehicle keeps whole files, in order, up to ``max_frames`` frames in all."""
    total = 0
    for f in files:
        if f.kept is not None:
            if total + len(f.kept.images) > max_frames:
                f.kept = None
            else:
                total += len(f.kept.images)


def _mapper(executor: Mapper | None, opts: ReadOptions, files: int) -> Mapper:
    """Where the files are read: the given executor's tasks (Ray), else worker processes
    (``opts.workers``), else here."""
    if executor is not None and executor.name != "local":
        return executor
    if opts.workers > 1 and files > 1:
        return Processes(opts.workers)
    return Serial()


def fleet_logs(dirs: Sequence[str | Path]) -> list[LogFile]:
    """The logs under the folders, the folders checked first (none inside another): one
    listing, which ``fleet_stats`` takes when its caller needs the count beforehand."""
    check_log_folders(dirs)
    return find_logs(dirs)


def fleet_stats(dirs: Sequence[str | Path], opts: ReadOptions,
                progress: Any = None, keep: KeepFrames | None = None,
                executor: Mapper | None = None,
                logs: Sequence[LogFile] | None = None) -> FleetStats:
    """Statistics of every vehicle under the folders, and FedRC weights across them. Refuses
    folders given twice or inside each other and the same log twice by content (held-out
    splits are the training commands' guard: ``guards.check_not_splits``). With ``keep``,
    the decoded frames are kept for training too, at most ``keep.max_frames`` per vehicle.
    With a (non-local) ``executor`` each file is a task there (pooled by the associative
    Eqs. 7-9 afterwards, in the files' order)."""
    if logs is None:  # (given: the caller listed them with fleet_logs)
        logs = fleet_logs(dirs)
    jobs = [(lf.path, opts, keep) for lf in logs]
    results: list[FileStats] = []
    for fs in _mapper(executor, opts, len(jobs)).map(_one, jobs):
        results.append(fs)
        if progress:
            progress(fs)
    check_distinct_logs((fs.path, fs.sha256) for fs in results)
    groups: dict[str, list[FileStats]] = {}
    for lf, fs in zip(logs, results, strict=True):
        groups.setdefault(fs.vehicle_id or lf.folder_vehicle, []).append(fs)
    vehicles = []
    for vid in sorted(groups):
        files = groups[vid]
        if keep is not None:
            _bound_kept(files, keep.max_frames)
        moments = [m for f in files for m in f.moments]
        if not moments:
            raise FedrcError(f"vehicle {vid!r} has no labelled frames "
                             f"({', '.join(f.path for f in files)})")
        spaces = {f.report.get("label_space") for f in files} - {None}
        space = opts.label_space or (spaces.pop() if len(spaces) == 1 else None)
        if opts.label_space is None and len(spaces) > 1:
            raise FedrcError(f"vehicle {vid!r} has logs in several label spaces")
        if space in SPACES:
            for f in files:  # drives without their own space are counted in the vehicle's
                if f.report.get("label_space") is None:
                    f.report["label_space"] = space
                    _, f.report["outside_labels"] = get_space(space).train_histogram(
                        np.asarray(f.mask_values, dtype=np.int64))
        try:
            g = vehicle_gaussian([m[0] for m in moments], [m[1] for m in moments])
        except FedrcError as exc:  # e.g. every frame one flat colour: no variance at all
            raise FedrcError(f"vehicle {vid!r} ({', '.join(f.path for f in files)}): "
                             f"{exc}") from exc
        vehicles.append(VehicleStats(vid, g, files, space))
    return FleetStats(vehicles, child_weights([v.gaussian for v in vehicles]), results)
