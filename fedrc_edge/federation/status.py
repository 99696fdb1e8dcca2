"""`fedrc status`: a federation at a glance, read from its folder or bucket alone (the JSON
is specified in formats/federation.md, "Status")."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NotRequired, TypedDict, cast

from ..cloud.runner import RoundMetrics, round_outcomes
from ..files import storage
from ..files.storage import location
from ..formats.checkpoint import read_header
from ..formats.federation import (
    MAX_IGNORED,
    Current,
    Ignored,
    IgnoredDoc,
    Layout,
    Manifest,
    OutcomeDoc,
    current_round,
    read_manifest,
    read_record,
    read_round,
    round_bytes,
)
from ..formats.federation_rules import RulesDoc
from ..formats.signing import Roster

TRUST_SIGNED = ("signed: every object is checked against the roster's keys; what no key "
                "attributes is ignored")
TRUST_UNSIGNED = "unsigned: trusts every writer of the folder or bucket"


class RoundStatus(TypedDict):
    """One round in `fedrc status` (formats/federation.md, "Status")."""

    round: int
    global_sha256: str | None  # None: the open round
    edges: list[OutcomeDoc]
    ignored: NotRequired[list[IgnoredDoc]]  # every round has it, listed after the rest
    ignored_count: NotRequired[int]  # when more were found than are listed
    closed_at: NotRequired[str]  # a closed round with a record
    closed_by: NotRequired[str]
    metrics: NotRequired[RoundMetrics | None]  # the record's, as the cloud wrote them
    eval_error: NotRequired[dict[str, str]]  # the evaluation failed: its kind and message
    quorum: NotRequired[int]  # the open round
    deadline: NotRequired[str | None]
    bytes: NotRequired[dict[str, int | None]]  # up (contributions), global, delta, per edge


class FederationStatus(TypedDict):
    """`fedrc status --json`: what the status page and the lines are made from."""

    federation: str
    round: int
    ended: bool
    started_at: str | None
    rules: RulesDoc
    signed: bool
    trust: str
    roster: list[str] | None
    ignored: list[IgnoredDoc]
    rounds: list[RoundStatus]


def federation_status(fed: str | Path, roster: Roster | None = None) -> FederationStatus:
    """Rules, the newest published global's round, and per round its global's sha256,
    every contribution with its status (merged, refused, late, pending) and weight, and
    the objects its readers ignored. With ``roster``, the manifest must be the cloud's
    (as an edge given --trusted-keys checks it)."""
    layout = Layout(location(fed))
    manifest = read_manifest(layout)
    if roster is not None:
        manifest.verify(str(layout.manifest), roster)
    cur = current_round(layout, manifest)
    newest = cur.round
    while read_round(layout, manifest, newest + 1).global_ is not None:
        newest += 1  # CURRENT is a hint: the globals are the truth
    rules = manifest.rules
    ended = rules.rounds is not None and newest >= rules.rounds
    rounds = [RoundStatus(round=0, global_sha256=manifest.base_sha256, edges=[],
                          ignored=[i.to_json() for i in read_round(layout, manifest, 0).ignored])]
    rounds += [_closed_round(layout, manifest, r) for r in range(1, newest + 1)]
    if not ended:
        rounds.append(_open_round(layout, manifest, cur, newest + 1))
    return FederationStatus(
        federation=str(fed), round=newest, ended=ended, started_at=manifest.created_at,
        rules=rules.to_json(), signed=manifest.is_signed,
        trust=TRUST_SIGNED if manifest.is_signed else TRUST_UNSIGNED,
        roster=None if manifest.roster is None else sorted(manifest.roster),
        ignored=[i.to_json() for i in cur.ignored], rounds=rounds)


def _closed_round(layout: Layout, manifest: Manifest, r: int) -> RoundStatus:
    objs = read_round(layout, manifest, r)
    assert objs.global_ is not None
    record, foreign = read_record(manifest, objs)
    head = read_header(objs.global_.loc)
    edges, ignored = round_outcomes(manifest, objs, head, closed=True)
    sha = record.global_sha256 if record is not None else storage.sha256(objs.global_.loc)
    doc = RoundStatus(round=r, global_sha256=sha, edges=[e.to_json() for e in edges],
                      bytes=round_bytes(objs).to_json())
    if record is not None:
        doc["closed_at"] = _utc(record.closed_at)
        doc["closed_by"] = record.closed_by
        # a record's metrics have RoundMetrics' shape: `formats.federation` checks it
        doc["metrics"] = None if record.metrics is None else cast(RoundMetrics,
                                                                  dict(record.metrics))
        if record.eval_error is not None:
            doc["eval_error"] = {"kind": record.eval_error.kind,
                                 "message": record.eval_error.message}
    _list_ignored(doc, [*ignored, *([foreign] if foreign else [])])
    return doc


def _open_round(layout: Layout, manifest: Manifest, cur: Current, r: int) -> RoundStatus:
    objs = read_round(layout, manifest, r)
    edges, ignored = round_outcomes(manifest, objs, None, closed=False)
    rules = manifest.rules
    doc = RoundStatus(round=r, global_sha256=None, edges=[e.to_json() for e in edges],
                      quorum=rules.quorum,
                      deadline=None if rules.deadline_s is None or r != cur.round + 1
                      else _utc(cur.closed_at + rules.deadline_s),
                      bytes=round_bytes(objs).to_json())
    _list_ignored(doc, ignored)
    return doc


def _list_ignored(doc: RoundStatus, ignored: list[Ignored]) -> None:
    """The first ``MAX_IGNORED`` foreign objects by name, and how many there were."""
    doc["ignored"] = [i.to_json() for i in ignored[:MAX_IGNORED]]
    if len(ignored) > MAX_IGNORED:
        doc["ignored_count"] = len(ignored)


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def status_lines(doc: FederationStatus) -> list[str]:
    """The status for a person: the rules, then one line a round and one an edge."""
    rules = doc["rules"]
    lines = [f"federation {doc['federation']}: round {doc['round']}"
             + (" (ended)" if doc["ended"] else "")
             + f"; rules: {json.dumps(rules, separators=(', ', ': '))}",
             f"trust: {doc['trust']}"]
    lines += [_ignored_line(i) for i in doc["ignored"]]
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
        moved = rd.get("bytes")
        if moved:
            head += f", {_mib(moved['up'])} MiB up"
            if moved.get("down_per_edge") is not None:
                head += f", {_mib(moved['down_per_edge'])} MiB down an edge"
        failed = rd.get("eval_error")
        if failed:
            head += f", evaluation failed ({failed['kind']}): {failed['message']}"
        lines.append(head)
        for e in rd["edges"]:
            weight = "" if e["weight"] is None else f" weight {e['weight']:.4f}"
            why = f" ({e['kind']}: {e['reason']})" if e.get("reason") else ""
            lines.append(f"  {e['id']:<20} {e['status']:<8}{weight} {e['sha256'][:16]}...{why}")
        lines += [f"  {_ignored_line(i)}" for i in rd.get("ignored", [])]
        if rd.get("ignored_count"):
            lines.append(f"  ... {rd['ignored_count']} foreign objects in all")
    return lines


def _mib(n: int | None) -> str:
    return "?" if n is None else f"{n / 2**20:.2f}"


def _ignored_line(i: IgnoredDoc) -> str:
    return f"ignored ({i['why']}, {i['kind']}): {i['path']} claims {i['claims']}"
