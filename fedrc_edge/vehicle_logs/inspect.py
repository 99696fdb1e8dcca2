"""`fedrc inspect LOG.mcap`: vehicle, topics, types, counts, pairs, time range, damage."""

from __future__ import annotations

from typing import Any

from ..files import storage
from ..files.storage import Location
from .limits import DEFAULT_LIMITS, DecodeLimits
from .reader import DEFAULT_TOPICS, Topics, VehicleLog


def inspect_log(path: Location, topics: Topics = DEFAULT_TOPICS,
                limits: DecodeLimits = DEFAULT_LIMITS) -> tuple[dict[str, Any], str]:
    """Read the whole log as training would, and describe what it holds and lost."""
    log = VehicleLog(path, topics, limits=limits)
    for _ in log.frames():
        pass
    rep = log.report
    vehicle = rep.vehicle_id or storage.name(storage.parent(path))
    found = storage.info(path)
    doc = {"path": str(path), "sha256": storage.sha256(path),
           "bytes": found.size if found is not None else 0,
           "vehicle_id": vehicle, "vehicle_id_from": "metadata" if rep.vehicle_id else "folder",
           **{k: v for k, v in rep.to_json().items() if k not in ("path", "vehicle_id")}}
    lines = [f"{path}: vehicle {vehicle} (from {doc['vehicle_id_from']}), "
             f"label space {rep.label_space or 'not recorded'}"]
    for topic, t in sorted(rep.topics.items()):
        lines.append(f"  {topic:<24} {t['count']:>7} msgs  {t['type']} ({t['encoding']})")
    lines.append(f"  pairs {rep.pairs}, unlabeled images {rep.unlabeled}, masks without image "
                 f"{rep.orphan_masks}, undecodable {rep.skipped}")
    if rep.image_size is not None:
        lines.append(f"  images {rep.image_size[0]}x{rep.image_size[1]} (width x height)")
    if rep.first_stamp is not None and rep.last_stamp is not None:
        lines.append(f"  stamps {rep.first_stamp} .. {rep.last_stamp} "
                     f"({(rep.last_stamp - rep.first_stamp) / 1e9:.3f} s)")
    lines.append(f"  chunks {rep.chunks} ({rep.chunks_lost} lost), "
                 + ("complete" if rep.complete else "INCOMPLETE"))
    if rep.unknown_channel:
        lines.append(f"  messages without a channel: {rep.unknown_channel} (their channel's "
                     "definition was lost)")
    for d in rep.damage:
        lines.append(f"  damage at byte {d['offset']}: {d['what']}")
    for reason, count in rep.skip_reasons.items():
        lines.append(f"  skipped {count}x: {reason}")
    return doc, "\n".join(lines)
