"""`fedrc status`: a federation at a glance, read from its folder or bucket alone (the JSON
is specified in formats/federation.md, "Status")."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from . import storage
from .cloud.runner import round_outcomes
from .formats.checkpoint import read_header
from .formats.federation import (
    Layout,
    Manifest,
    Pointer,
    read_manifest,
    read_pointer,
    read_record,
)
from .storage import location


def federation_status(fed: str | Path) -> dict[str, Any]:
    """Rules, the newest published global's round, and per round its global's sha256 and
    every contribution with its status (merged, refused, late, pending) and weight."""
    layout = Layout(location(fed))
    manifest = read_manifest(layout)
    ptr = read_pointer(layout)
    newest = ptr.round
    while storage.info(layout.global_path(newest + 1)) is not None:
        newest += 1  # CURRENT is a hint: the globals are the truth
    rules = manifest.rules
    ended = rules.rounds is not None and newest >= rules.rounds
    rounds = [{"round": 0, "global_sha256": manifest.base_sha256, "edges": []}]
    rounds += [_closed_round(layout, r) for r in range(1, newest + 1)]
    if not ended:
        rounds.append(_open_round(layout, manifest, ptr, newest + 1))
    return {"federation": str(fed), "round": newest, "ended": ended,
            "rules": rules.to_json(), "signed": manifest.signer is not None,
            "roster": None if manifest.roster is None else sorted(manifest.roster),
            "rounds": rounds}


def _closed_round(layout: Layout, r: int) -> dict[str, Any]:
    record = read_record(layout, r)
    head = read_header(layout.global_path(r))
    edges = round_outcomes(layout, r, head, closed=True)
    sha = record.global_sha256 if record is not None else storage.sha256(layout.global_path(r))
    doc: dict[str, Any] = {"round": r, "global_sha256": sha,
                           "edges": [e.to_json() for e in edges]}
    if record is not None:
        doc.update(closed_at=_utc(record.closed_at), closed_by=record.closed_by,
                   metrics=None if record.metrics is None else dict(record.metrics))
    return doc


def _open_round(layout: Layout, manifest: Manifest, ptr: Pointer, r: int) -> dict[str, Any]:
    edges = round_outcomes(layout, r, None, closed=False)
    rules = manifest.rules
    return {"round": r, "global_sha256": None, "edges": [e.to_json() for e in edges],
            "quorum": rules.quorum,
            "deadline": None if rules.deadline_s is None or r != ptr.round + 1
            else _utc(ptr.closed_at + rules.deadline_s)}


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def status_lines(doc: dict[str, Any]) -> list[str]:
    """The status for a person: the rules, then one line a round and one an edge."""
    rules = doc["rules"]
    lines = [f"federation {doc['federation']}: round {doc['round']}"
             + (" (ended)" if doc["ended"] else "")
             + f"; rules: {json.dumps(rules, separators=(', ', ': '))}"]
    for rd in doc["rounds"]:
        sha = rd["global_sha256"]
        head = f"round {rd['round']}: " + (f"global {sha[:16]}..." if sha else "open")
        if rd.get("closed_by"):
            head += f", closed {rd['closed_at']} by {rd['closed_by']}"
        if rd.get("deadline"):
            head += f", deadline {rd['deadline']}"
        metrics = rd.get("metrics")
        if metrics:
            head += f", mIoU {metrics['paper']['mIoU']:.2f} (paper)"
        lines.append(head)
        for e in rd["edges"]:
            weight = "" if e["weight"] is None else f" weight {e['weight']:.4f}"
            why = f" ({e['kind']}: {e['reason']})" if e.get("reason") else ""
            lines.append(f"  {e['id']:<20} {e['status']:<8}{weight} {e['sha256'][:16]}...{why}")
    return lines
