"""The cloud's side of a federation that runs itself (`fedrc cloud start`, `fedrc cloud run`).

``start_federation`` writes round 0's global, ``CURRENT`` and, last, the manifest: a
federation exists exactly when its manifest does. ``cloud_step`` is one idempotent step a
scheduler can repeat: it closes the open round when its quorum is in (or its deadline has
passed with enough edges), merging exactly the contributions it listed with today's merge,
publishes the next global create-only, records the round, and moves ``CURRENT``. Every
step starts from the files alone, so a cloud killed anywhere is resumed by running it again
(formats/federation.md, "Commit protocol").
"""

from __future__ import annotations

import json
import time
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import storage
from ..errors import ClaimError, FedrcError, UsageError
from ..formats.checkpoint import Written, open_checkpoint, read_header
from ..formats.federation import (
    MAX_SMALL,
    EdgeOutcome,
    Layout,
    Manifest,
    Pointer,
    RoundRecord,
    Rules,
    read_manifest,
    read_pointer,
    read_record,
    read_refusals,
    write_pointer,
)
from ..formats.header import Header
from ..formats.provenance import created_at
from ..formats.signing import CLOUD_ID, Roster, SigningKey, TrustError, require_valid
from ..storage import Location, location
from ..strategies.robust import robust_from_json
from .cloud_round import Merged, MergeOptions, merge

Say = Callable[[str], None]


def _quiet(_: str) -> None:
    """No log lines (the library's default; the CLI logs every action)."""


def start_federation(fed: str | Path, base: str | Path, rules: Rules,
                     roster: Roster | None = None, sign_key: SigningKey | None = None,
                     eval_logs: Sequence[str | Path] = (), clock: Callable[[], float] = time.time
                     ) -> Manifest:
    """Create a federation at ``fed`` from the global checkpoint ``base``: round 0's global,
    ``CURRENT``, then the manifest (signed with ``sign_key``). An existing federation is
    refused; a start that was interrupted before its manifest is completed by the same
    command with the same base."""
    layout = Layout(location(fed))
    if storage.read_if_present(layout.manifest, MAX_SMALL) is not None:
        raise FedrcError(f"{fed}: a federation exists there already; starting again is a "
                         "new federation: give another folder or prefix")
    sha = _check_base(base, roster)
    if sign_key is not None and roster is not None \
            and roster.fingerprints.get(CLOUD_ID) != sign_key.signer_record().fingerprint:
        raise UsageError(f"--sign-key is not the key {roster.source} registers for "
                         f"{CLOUD_ID!r}: the edges would refuse every global")
    g0 = layout.global_path(0)
    storage.ensure_folder(storage.parent(g0))
    found = storage.info(g0)
    if found is None:
        storage.copy_file(location(base), g0)
    elif storage.sha256(g0) != sha:
        raise FedrcError(f"{g0}: an interrupted start left another base there; give the same "
                         "--base, or start a new federation elsewhere")
    write_pointer(layout, Pointer(0, sha, clock()))
    manifest = Manifest(created_at(), sha, rules,
                        None if roster is None else dict(roster.fingerprints),
                        tuple(str(d) for d in eval_logs))
    if sign_key is not None:
        manifest = manifest.signed(sign_key)
    if not storage.create_only(layout.manifest, manifest.to_bytes()):
        raise FedrcError(f"{fed}: another start created this federation meanwhile")
    return manifest


def _check_base(base: str | Path, roster: Roster | None) -> str:
    """The base is a global checkpoint whose signature holds (with a roster: the cloud's);
    returns its sha256."""
    with open_checkpoint(base) as ck:
        if ck.header.kind != "global":
            raise FedrcError(f"{base}: is an {ck.header.kind} checkpoint; a federation "
                             "starts from a global checkpoint (fedrc init)")
        sha, check = ck.hash_and_verify()
    require_valid(str(base), check)
    if roster is not None:
        roster.check(str(base), CLOUD_ID, check)
    return sha


@dataclass(frozen=True)
class CloudAction:
    """What one step did: ``closed`` (a round), ``waiting`` (for its quorum or deadline) or
    ``federation-ended``; the round concerned and one line for the log."""

    action: str
    round: int
    message: str
    record: RoundRecord | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"action": self.action, "round": self.round,
                               "message": self.message}
        if self.record is not None:
            out["record"] = json.loads(self.record.to_bytes())
        return out


@dataclass(frozen=True)
class CloudOptions:
    """What the cloud runner holds that the shared folder does not: the cloud's private key
    (when the manifest is signed) and the device it evaluates on."""

    sign_key: SigningKey | None = None
    device: str = "auto"


def cloud_step(fed: str | Path, opts: CloudOptions | None = None,
               clock: Callable[[], float] = time.time, say: Say = _quiet,
               manifest: Manifest | None = None) -> CloudAction:
    """One step: close the open round if its rules say so, else report what it waits for.
    ``manifest`` (immutable) may be passed back in by a caller that polls."""
    opts = opts or CloudOptions()
    layout = Layout(location(fed))
    manifest = manifest or read_manifest(layout)
    _check_sign_key(manifest, opts.sign_key, str(fed))
    ptr = read_pointer(layout)
    rules = manifest.rules
    if rules.rounds is not None and ptr.round >= rules.rounds:
        return CloudAction("federation-ended", ptr.round,
                           f"federation ended: round {ptr.round} of {rules.rounds} closed")
    r = ptr.round + 1
    contributions = storage.files(layout.edges_folder(r), ".fedrc")
    closed_by = _closes_by(rules, ptr, len(contributions), clock())
    if closed_by is None:
        return CloudAction("waiting", r, _waiting_line(rules, ptr, r, len(contributions)))
    sha = None
    if storage.info(layout.global_path(r)) is None:
        published = _merge_round(layout, manifest, ptr, r, contributions, opts, say)
        if published is None:
            return CloudAction("waiting", r, f"round {r}: too few contributions left after "
                               f"refusals (at least {rules.min_edges}); waiting for more")
        sha = published.sha256
    record = _record_round(layout, manifest, r, closed_by, opts, clock, sha)
    write_pointer(layout, Pointer(r, record.global_sha256, record.closed_at))
    merged = sum(e.status == "merged" for e in record.edges)
    return CloudAction("closed", r, f"closed round {r} by {closed_by}: merged {merged} "
                       f"edge(s), refused {sum(e.status == 'refused' for e in record.edges)}; "
                       f"global sha256 {record.global_sha256}", record)


def _check_sign_key(manifest: Manifest, key: SigningKey | None, where: str) -> None:
    if manifest.signer is None:
        if key is not None:
            raise UsageError(f"{where}: the federation was started unsigned; its globals are "
                             "not signed (drop --sign-key)")
        return
    if key is None:
        raise UsageError(f"{where}: the federation's globals are signed: give --sign-key "
                         "(the key that signed its manifest)")
    if key.signer_record().fingerprint != manifest.signer.fingerprint:
        raise UsageError(f"{where}: --sign-key is not the key that signed the manifest "
                         f"(sha256:{manifest.signer.fingerprint})")


def _closes_by(rules: Rules, ptr: Pointer, arrived: int, now: float) -> str | None:
    """``quorum`` or ``deadline`` when the open round closes now, else None."""
    if arrived >= rules.quorum:
        return "quorum"
    if rules.deadline_s is not None and now >= ptr.closed_at + rules.deadline_s \
            and arrived >= rules.min_edges:
        return "deadline"
    return None


def _waiting_line(rules: Rules, ptr: Pointer, r: int, arrived: int) -> str:
    line = f"round {r}: {arrived} of {rules.quorum} edge(s) in"
    if rules.deadline_s is not None:
        at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(ptr.closed_at + rules.deadline_s))
        line += f"; deadline {at} (then at least {rules.min_edges} edge(s))"
    return line


def _merge_round(layout: Layout, manifest: Manifest, ptr: Pointer, r: int,
                 contributions: list[Location], opts: CloudOptions, say: Say
                 ) -> Merged | Written | None:
    """Merge exactly the listed contributions into round r's global, leaving out (and
    recording, one object each, before the global exists) every edge the merge refuses;
    None when fewer than ``min_edges`` are left. Another cloud publishing the global first
    ends this attempt without a second one (its global is returned)."""
    refused = read_refusals(layout, r)
    kept = [c for c in contributions if storage.name(c) not in refused]
    merge_opts = MergeOptions(
        base_path=layout.global_path(ptr.round), sign_key=opts.sign_key,
        roster=manifest.roster_of(f"{layout.root} (manifest roster)"),
        max_update_ratio=manifest.rules.max_update_ratio,
        drop_outliers=manifest.rules.drop_outliers, max_weight=manifest.rules.max_weight,
        robust=None if manifest.rules.robust is None else robust_from_json(
            manifest.rules.robust))
    out = layout.global_path(r)
    storage.sweep_temps(out)
    while len(kept) >= manifest.rules.min_edges and kept:
        try:
            return merge(kept, out, merge_opts)
        except FedrcError as exc:
            culprit = next((c for c in kept if str(exc).startswith(f"{c}:")), None)
            if culprit is None:
                if storage.info(out) is not None:
                    say(f"round {r}: another cloud run published the global first")
                    return Written(str(out), storage.sha256(out), read_header(out))
                raise
            outcome = _refusal(culprit, exc)
            storage.ensure_folder(layout.refusals_folder(r))
            storage.create_only(layout.refusal_path(r, _id_of_name(culprit)),
                                json.dumps(outcome.to_json()).encode())
            say(f"round {r}: refused {outcome.id} ({outcome.kind}): {outcome.reason}")
            kept.remove(culprit)
    return None


def _refusal(path: Location, exc: FedrcError) -> EdgeOutcome:
    """The record of a contribution the merge refused: its id (its header's when the
    header can be read), sha256, a kind and the one-line reason."""
    kind = "invalid"
    if isinstance(exc, TrustError):
        kind = exc.kind
    elif isinstance(exc, ClaimError):
        kind = "screened" if exc.field in ("update", "parameters") else "failed-claim"
    try:
        ident = read_header(path).id
    except FedrcError:
        ident = _id_of_name(path)
    reason = str(exc).splitlines()[0][len(str(path)) + 2:][:500]
    return EdgeOutcome(ident, storage.sha256(path), "refused", None, reason, kind)


def _id_of_name(path: Location) -> str:
    """The edge id a contribution's file name encodes (``edge.runner`` names it)."""
    return urllib.parse.unquote(storage.name(path).removesuffix(".fedrc"))


def _record_round(layout: Layout, manifest: Manifest, r: int, closed_by: str,
                  opts: CloudOptions, clock: Callable[[], float], sha: str | None
                  ) -> RoundRecord:
    """Round r's record (create-only; one that exists is the record), from the global the
    round published, the refusals, and what else sits in the round's folder."""
    existing = read_record(layout, r)
    if existing is not None:
        return existing
    head = read_header(layout.global_path(r))
    edges = round_outcomes(layout, r, head, closed=True)
    metrics = _evaluate(layout.global_path(r), manifest.eval_logs, opts.device)
    record = RoundRecord(r, sha or storage.sha256(layout.global_path(r)), clock(), closed_by,
                         tuple(edges), metrics)
    storage.sweep_temps(layout.record_path(r))
    if not storage.create_only(layout.record_path(r), record.to_bytes()):
        found = read_record(layout, r)
        assert found is not None
        return found
    return record


def round_outcomes(layout: Layout, r: int, head: Header | None, closed: bool
                   ) -> list[EdgeOutcome]:
    """Every contribution to round r: merged (the global's children, with weights), refused
    (the refusal objects), and the rest late (the round is closed) or pending (it is open).
    ``head`` is round r's global's header, when it exists."""
    merged = {} if head is None else {c.sha256: c for c in head.children}
    refused = read_refusals(layout, r)
    out = [EdgeOutcome(c.id, c.sha256, "merged", c.weight)
           for c in (head.children if head is not None else ()) if c.sha256 is not None]
    out += sorted(refused.values(), key=lambda e: e.id)
    paths = {str(i.path): i.sha256 for i in head.provenance.inputs if i.role == "edge"} \
        if head is not None else {}
    for path in storage.files(layout.edges_folder(r), ".fedrc"):
        if storage.name(path) in refused:
            continue
        sha = paths.get(str(path))
        if sha is not None and sha in merged:
            continue
        sha = sha or storage.sha256(path)
        if sha in merged:
            continue
        out.append(EdgeOutcome(_header_id(path), sha, "late" if closed else "pending"))
    return out


def _header_id(path: Location) -> str:
    try:
        return read_header(path).id
    except FedrcError:
        return _id_of_name(path)


def _evaluate(checkpoint: Location, logs: Sequence[str], device: str
              ) -> dict[str, Any] | None:
    """The new global's metrics on the cloud's own logs (both definitions)."""
    if not logs:
        return None
    from ..evaluation import evaluate

    doc = evaluate(checkpoint, list(logs), device=device)
    keys = ("mIoU", "mPrecision", "mRecall", "mF1")
    return {"frames": doc["frames"], "paper": {k: doc["paper"][k] for k in keys},
            "dataset": {k: doc["dataset"][k] for k in keys}}
