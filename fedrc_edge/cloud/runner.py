"""The cloud's side of a federation that runs itself (`fedrc cloud start`, `fedrc cloud run`).

``start_federation`` writes round 0's global, ``CURRENT`` and, last, the manifest: a
federation exists exactly when its manifest does. ``cloud_step`` is one idempotent step a
scheduler can repeat: it lists the open round once, keeps the contributions their edges
sealed (the rest is ignored, never counted), closes the round when its quorum is in (or
its deadline has passed with enough edges), checks every contribution once from its size
and header, merges the rest with today's merge, publishes the next global create-only under
the cloud's sealed name, records the round, and moves ``CURRENT``. Every step starts from
the files alone, so a cloud killed anywhere is resumed by running it again
(formats/federation.md, "Commit protocol", "Threat model").
"""

from __future__ import annotations

import secrets
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NotRequired, TypedDict

from ..errors import ClaimError, FedrcError, UsageError
from ..files import storage
from ..files.storage import Location, location
from ..formats.checkpoint import Written, open_checkpoint, read_header
from ..formats.compressed import check_codec, codec_of, open_decoded
from ..formats.federation import (
    MAX_IGNORED,
    MAX_SMALL,
    Contribution,
    Current,
    EdgeOutcome,
    EvalSettings,
    Ignored,
    Layout,
    Manifest,
    Pointer,
    RoundObjects,
    RoundRecord,
    Rules,
    StepError,
    current_round,
    read_manifest,
    read_record,
    read_refusals,
    read_round,
    write_pointer,
    write_record,
    write_refusals,
)
from ..formats.header import CodecRecord, Header, StrategyRecord
from ..formats.provenance import created_at
from ..formats.signing import CLOUD_ID, Roster, SigningKey, TrustError, require_valid
from ..maths.metrics import HEADLINE, Worst
from ..strategies.robust import robust_from_json
from .cloud_round import Merged, MergeOptions, check_edge_alone, merge
from .downlink import publish_global
from .screening import check_base_rules

Say = Callable[[str], None]
SIZE_FACTOR = 3  # a contribution holds the model and at most two models' worth of state


def _quiet(_: str) -> None:
    """No log lines (the library's default; the CLI logs every action)."""


def start_federation(fed: str | Path, base: str | Path, rules: Rules,
                     roster: Roster | None = None, sign_key: SigningKey | None = None,
                     eval_logs: Sequence[str | Path] = (), clock: Callable[[], float] = time.time,
                     eval_by_folder: bool = False, eval_settings: EvalSettings | None = None,
                     device: str = "auto") -> Manifest:
    """Create a federation at ``fed`` from the global checkpoint ``base``: round 0's global,
    ``CURRENT``, then the manifest (signed with ``sign_key``), with a random nonce that
    makes its identity its own. The evaluation logs are checked first, by scoring the base
    on them as each round's global will be (readable, labelled, a label space that fits
    the model): a mistake there is refused before anything is written. An existing
    federation is refused; a start that was interrupted before its manifest is completed
    by the same command with the same base."""
    layout = Layout(location(fed))
    if storage.read_if_present(layout.manifest, MAX_SMALL) is not None:
        raise FedrcError(f"{fed}: a federation exists there already; starting again is a "
                         "new federation: give another folder or prefix")
    sha, rules = _check_base(base, roster, rules)
    settings = eval_settings or EvalSettings()
    if eval_logs:
        try:
            _evaluate(location(base), [str(d) for d in eval_logs], device, eval_by_folder,
                      settings)
        except FedrcError as exc:
            raise FedrcError(f"--eval-logs: {exc}") from exc
    manifest = _new_manifest(sha, rules, roster, sign_key, eval_logs, eval_by_folder,
                             settings if eval_logs else None)
    g0 = layout.global_path(0, manifest.seal_for(sign_key, 0, "global", CLOUD_ID))
    storage.ensure_folder(storage.parent(g0))
    found = read_round(layout, manifest, 0).global_
    if found is None:
        storage.copy_file(location(base), g0)
    elif storage.name(found.loc) != storage.name(g0) or storage.sha256(g0) != sha:
        raise FedrcError(f"{found.loc}: an interrupted start left another base there; give "
                         "the same --base, or start a new federation elsewhere")
    write_pointer(layout, manifest, Pointer(0, storage.name(g0), sha, clock()), sign_key)
    if not storage.create_only(layout.manifest, manifest.to_bytes()):
        raise FedrcError(f"{fed}: another start created this federation meanwhile")
    return manifest


def _new_manifest(sha: str, rules: Rules, roster: Roster | None, sign_key: SigningKey | None,
                  eval_logs: Sequence[str | Path], eval_by_folder: bool,
                  settings: EvalSettings | None) -> Manifest:
    """The manifest of a new federation: signed, with every party's public key, when the
    cloud signs (then every object is sealed by its writer, so the roster must give keys,
    not only fingerprints)."""
    keys = None
    if sign_key is not None:
        if roster is None:
            raise UsageError("a signed federation needs --trusted-keys: the roster of the "
                             "keys that seal each edge's contributions")
        if roster.fingerprints.get(CLOUD_ID) != sign_key.signer_record().fingerprint:
            raise UsageError(f"--sign-key is not the key {roster.source} registers for "
                             f"{CLOUD_ID!r}: the edges would refuse every global")
        lacking = sorted(set(roster.fingerprints) - set(roster.public_keys))
        if lacking:
            raise UsageError(f"{roster.source}: {', '.join(map(repr, lacking))} given by "
                             "fingerprint only; a federation's roster names each key file "
                             "(readers check seals with the keys themselves)")
        keys = dict(roster.public_keys)
    manifest = Manifest(created_at(), sha, rules,
                        None if roster is None else dict(roster.fingerprints),
                        tuple(str(d) for d in eval_logs), keys=keys,
                        eval_by_folder=eval_by_folder, eval=settings,
                        nonce=secrets.token_hex(16))
    return manifest if sign_key is None else manifest.signed(sign_key)


def _check_base(base: str | Path, roster: Roster | None, rules: Rules) -> tuple[str, Rules]:
    """The base is a global checkpoint whose signature holds (with a roster: the cloud's);
    returns its sha256, and the rules with the base's codec when the rules name none (a
    codec the base records is the federation's; another one is refused)."""
    with open_checkpoint(base) as ck:
        if ck.header.kind != "global":
            raise FedrcError(f"{base}: is an {ck.header.kind} checkpoint; a federation "
                             "starts from a global checkpoint (fedrc init)")
        sha, check = ck.hash_and_verify()
        recorded = ck.header.codec
    require_valid(str(base), check)
    if roster is not None:
        roster.check(str(base), CLOUD_ID, check)
    wanted = rules.codec_record
    if recorded is not None and wanted is not None and recorded.text() != wanted.text():
        raise UsageError(f"--compress {wanted.text()} contradicts the base's codec "
                         f"{recorded.text()} (chosen at fedrc init)")
    if recorded is not None and wanted is None:
        rules = replace(rules, codec=recorded.to_json())
    return sha, rules


@dataclass(frozen=True)
class CloudAction:
    """What one step did: ``closed`` (a round), ``waiting`` (for its quorum or deadline) or
    ``federation-ended``; the round concerned and one line for the log."""

    action: str
    round: int
    message: str
    record: RoundRecord | None = None

    def to_json(self) -> dict[str, object]:
        out: dict[str, Any] = {"action": self.action, "round": self.round,
                               "message": self.message}
        if self.record is not None:
            out["record"] = self.record.body()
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
    ``manifest`` (immutable, its signature checked) may be passed back in by a caller that
    polls."""
    opts = opts or CloudOptions()
    layout = Layout(location(fed))
    if manifest is None:
        manifest = read_manifest(layout)
        manifest.verify(str(layout.manifest), None)  # a changed manifest is refused
    _check_sign_key(manifest, opts.sign_key, str(fed))
    cur, objs = _catch_up(layout, manifest, opts, say)
    rules = manifest.rules
    if rules.rounds is not None and cur.round >= rules.rounds:
        return CloudAction("federation-ended", cur.round,
                           f"federation ended: round {cur.round} of {rules.rounds} closed")
    r = objs.round
    closed_by = _closes_by(rules, cur, len(objs.contributions), clock())
    if objs.global_ is None:
        if closed_by is None:
            return CloudAction("waiting", r, _waiting_line(rules, cur, r, objs))
        published = _merge_round(layout, manifest, cur, objs, opts, say)
        if published is None:
            return CloudAction("waiting", r, f"round {r}: too few contributions left after "
                               f"refusals (at least {rules.min_edges}); waiting for more")
        objs = read_round(layout, manifest, r)
    assert objs.global_ is not None
    record = _record_round(layout, manifest, objs, closed_by or "deadline", opts, clock, say)
    write_pointer(layout, manifest, Pointer(r, storage.name(objs.global_.loc),
                                            record.global_sha256, record.closed_at),
                  opts.sign_key)
    merged = sum(e.status == "merged" for e in record.edges)
    ignored = f", ignored {record.ignored_count} foreign object(s)" \
        if record.ignored_count else ""
    return CloudAction("closed", r, f"closed round {r} by {record.closed_by}: merged {merged} "
                       f"edge(s), refused {sum(e.status == 'refused' for e in record.edges)}"
                       f"{ignored}; global sha256 {record.global_sha256}", record)


def _catch_up(layout: Layout, manifest: Manifest, opts: CloudOptions, say: Say
              ) -> tuple[Current, RoundObjects]:
    """The newest closed round and the open round's listing. ``CURRENT`` is a hint: every
    round after it whose global and record the cloud published is closed (an old genuine
    ``CURRENT`` planted again, or a cloud stopped before moving it), and ``CURRENT`` is
    moved on; a global without its record is a step to finish (the caller does). The
    temp files a cloud killed after publishing left beside such a round's global or record
    are removed."""
    cur = current_round(layout, manifest)
    start = cur.round
    objs = read_round(layout, manifest, cur.round + 1)
    while objs.global_ is not None:
        storage.sweep_temps(objs.global_.loc)
        storage.sweep_temps(layout.record_path(objs.round, manifest.seal_for(
            opts.sign_key, objs.round, "record", CLOUD_ID)))
        record, _ = read_record(manifest, objs)
        if record is None:
            break
        cur = Current(objs.round, objs.global_.loc, record.global_sha256, record.closed_at)
        objs = read_round(layout, manifest, cur.round + 1)
    if cur.round != start:
        say(f"CURRENT named round {start}, but round {cur.round} is closed; moved it on")
        write_pointer(layout, manifest, Pointer(cur.round, storage.name(cur.global_loc),
                                                cur.global_sha256 or "", cur.closed_at),
                      opts.sign_key)
    return cur, objs


def _check_sign_key(manifest: Manifest, key: SigningKey | None, where: str) -> None:
    if manifest.signer is None:
        if key is not None:
            raise UsageError(f"{where}: the manifest is unsigned, but --sign-key is given: "
                             "either the federation was started unsigned (drop --sign-key) "
                             "or its manifest was replaced (check it with fedrc status "
                             "--trusted-keys)")
        return
    if key is None:
        raise UsageError(f"{where}: the federation's globals are signed: give --sign-key "
                         "(the key that signed its manifest)")
    if key.signer_record().fingerprint != manifest.signer.fingerprint:
        raise UsageError(f"{where}: --sign-key is not the key that signed the manifest "
                         f"(sha256:{manifest.signer.fingerprint})")


def _closes_by(rules: Rules, cur: Current, arrived: int, now: float) -> str | None:
    """``quorum`` or ``deadline`` when the open round closes now, else None."""
    if arrived >= rules.quorum:
        return "quorum"
    if rules.deadline_s is not None and now >= cur.closed_at + rules.deadline_s \
            and arrived >= rules.min_edges:
        return "deadline"
    return None


def _waiting_line(rules: Rules, cur: Current, r: int, objs: RoundObjects) -> str:
    line = f"round {r}: {len(objs.contributions)} of {rules.quorum} edge(s) in"
    if rules.deadline_s is not None:
        at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(cur.closed_at + rules.deadline_s))
        line += f"; deadline {at} (then at least {rules.min_edges} edge(s))"
    if objs.ignored:
        line += f"; ignored {len(objs.ignored)} foreign object(s)"
    return line


def _merge_round(layout: Layout, manifest: Manifest, cur: Current, objs: RoundObjects,
                 opts: CloudOptions, say: Say) -> Merged | Written | None:
    """Merge the round's contributions into its global, after one pass that checks each
    from its size and header; every edge refused (then, or by the merge) is recorded
    before the global exists, all refusals of a pass in one object. None when fewer than
    ``min_edges`` are left. Another cloud publishing the global first ends this attempt
    without a second one (its global is returned)."""
    r = objs.round
    refused, _ = read_refusals(manifest, objs)
    roster = manifest.roster_of(f"{layout.root} (manifest roster)")
    base = storage.info(cur.global_loc)
    rules = read_header(cur.global_loc).strategy if base is not None else None
    fresh = [_precheck(c, cur, None if base is None else base.size, roster, rules,
                       manifest.rules.codec_record) for c in objs.contributions
             if c.id not in refused]
    for outcome in (o for o in fresh if isinstance(o, EdgeOutcome)):
        refused[outcome.id] = outcome
        say(f"round {r}: refused {outcome.id} ({outcome.kind}): {outcome.reason}")
    if any(isinstance(o, EdgeOutcome) for o in fresh):
        write_refusals(layout, manifest, r, list(refused.values()), opts.sign_key)
    kept = [c for c in objs.contributions if c.id not in refused]
    out = layout.global_path(r, manifest.seal_for(opts.sign_key, r, "global", CLOUD_ID))
    merge_opts = _merge_options(manifest, cur, opts, roster)  # merge's writer sweeps temps
    while len(kept) >= manifest.rules.min_edges and kept:
        try:
            return _merge_publish(layout, manifest, cur, r, [c.loc for c in kept], out,
                                  merge_opts, opts)
        except FedrcError as exc:
            culprit = next((c for c in kept if str(exc).startswith(f"{c.loc}:")), None)
            if culprit is None:
                if storage.info(out) is not None:
                    say(f"round {r}: another cloud run published the global first")
                    return Written(str(out), storage.sha256(out), read_header(out))
                raise
            outcome = _refusal(culprit, exc)
            refused[outcome.id] = outcome
            write_refusals(layout, manifest, r, list(refused.values()), opts.sign_key)
            say(f"round {r}: refused {outcome.id} ({outcome.kind}): {outcome.reason}")
            kept.remove(culprit)
    return None


def _merge_publish(layout: Layout, manifest: Manifest, cur: Current, r: int,
                   edges: list[Location], out: Location, merge_opts: MergeOptions,
                   opts: CloudOptions) -> Merged | Written:
    """The merge into round r's global at ``out``; with a codec, the merge's exact global
    (a local temp file) becomes the published one, ``G_{r-1} + decode(delta)``, with its
    delta and the cloud's carry beside it (cloud/downlink.py): the global first, so that
    the round is merged exactly when its global exists; a delta or carry a killed cloud did
    not write costs the edges a whole download, or the error feedback a round."""
    record = manifest.rules.codec_record
    if record is None:
        return merge(edges, out, merge_opts)
    c = codec_of(record, "the manifest")
    with tempfile.TemporaryDirectory(prefix="fedrc-merge-") as tmp:
        exact = Path(tmp) / "exact.fedrc"
        merged = merge(edges, exact, replace(merge_opts, sign_key=None))
        prev = read_round(layout, manifest, cur.round)
        key = opts.sign_key
        published = publish_global(
            exact, cur.global_loc, cur.global_sha256 or storage.sha256(cur.global_loc), out,
            layout.delta_path(r, manifest.seal_for(key, r, "delta", CLOUD_ID)), c,
            prev.carry.loc if prev.carry is not None else None,
            layout.carry_path(r, manifest.seal_for(key, r, "carry", CLOUD_ID)), key)
    return Merged(published.global_.path, published.global_.sha256, published.global_.header,
                  merged.warnings)


def _merge_options(manifest: Manifest, cur: Current, opts: CloudOptions,
                   roster: Roster | None) -> MergeOptions:
    rules = manifest.rules
    return MergeOptions(
        base_path=cur.global_loc, sign_key=opts.sign_key, roster=roster,
        max_update_ratio=rules.max_update_ratio, drop_outliers=rules.drop_outliers,
        max_weight=rules.max_weight,
        robust=None if rules.robust is None else robust_from_json(rules.robust))


def _precheck(c: Contribution, cur: Current, base_size: int | None, roster: Roster | None,
              rules: StrategyRecord | None = None, codec: CodecRecord | None = None
              ) -> EdgeOutcome | None:
    """A contribution checked once before any merge, from what costs no tensor read: its
    size against the base's (from the listing; a compressed one only from above), then its
    bounded header (merge's header checks, on a compressed one's decoded layout against
    the round's global; its id against the folder's, its base against the round's global,
    its strategy against that global's ``rules``, its codec against the manifest's)."""
    low = base_size // SIZE_FACTOR if base_size is not None and codec is None else 0
    if base_size is not None and not low <= c.size <= SIZE_FACTOR * base_size + (64 << 20):
        return EdgeOutcome(c.id, "", "refused", None, f"{c.size} bytes, where round "
                           f"{cur.round}'s global has {base_size}: not a contribution to it",
                           "invalid")
    try:
        with open_checkpoint(c.loc) as ck:
            h = ck.header
            check_codec(h, codec, str(c.loc), "as its manifest says")
            if h.codec_name == "none":
                check_edge_alone(ck, roster)
            else:
                with open_checkpoint(cur.global_loc) as base:
                    check_edge_alone(open_decoded(ck, base), roster)
            if h.id != c.id:
                raise FedrcError(f"{c.loc}: claims id {h.id!r} from {c.id!r}'s folder")
            if cur.global_sha256 is not None and (h.base is None
                                                  or h.base.sha256 != cur.global_sha256):
                raise FedrcError(f"{c.loc}: did not train from round {cur.round}'s global")
            if rules is not None:
                check_base_rules(str(c.loc), h.strategy, rules, f"round {cur.round}'s global")
    except FedrcError as exc:
        return _refusal(c, exc, sha="")
    return None


def _refusal(c: Contribution, exc: FedrcError, sha: str | None = None) -> EdgeOutcome:
    """The record of a contribution refused: its id (its folder's), sha256 (when read
    whole already), a kind and the one-line reason."""
    kind = "invalid"
    if isinstance(exc, TrustError):
        kind = exc.kind
    elif isinstance(exc, ClaimError):
        kind = "screened" if exc.field in ("update", "parameters") else "failed-claim"
    reason = str(exc).splitlines()[0].removeprefix(f"{c.loc}: ")[:500]
    return EdgeOutcome(c.id, storage.sha256(c.loc) if sha is None else sha, "refused", None,
                       reason, kind)


def _record_round(layout: Layout, manifest: Manifest, objs: RoundObjects, closed_by: str,
                  opts: CloudOptions, clock: Callable[[], float], say: Say) -> RoundRecord:
    """Round r's record (create-only under the cloud's sealed name; one the cloud signed
    already is the record), from the global the round published, the refusals, and what
    else sits in the round's folder. An evaluation that fails for any reason never blocks
    it: the record is written without metrics, with the failure's kind and message."""
    existing, _ = read_record(manifest, objs)
    if existing is not None:
        return existing
    assert objs.global_ is not None
    head = read_header(objs.global_.loc)
    edges, ignored = round_outcomes(manifest, objs, head, closed=True)
    metrics, failed = None, None
    try:
        metrics = _evaluate(objs.global_.loc, manifest.eval_logs, opts.device,
                            manifest.eval_by_folder, manifest.eval or EvalSettings())
    except Exception as exc:  # noqa: BLE001 - whatever fails, the round is recorded
        failed = StepError.of(exc)
        say(f"round {objs.round}: evaluation failed ({failed.kind}): {failed.message}; the "
            "round is recorded without metrics, the next round's evaluation tries again")
    record = RoundRecord(objs.round, storage.sha256(objs.global_.loc), clock(), closed_by,
                         tuple(edges), metrics, (), tuple(ignored[:MAX_IGNORED]), len(ignored),
                         failed)
    if not write_record(layout, manifest, record, opts.sign_key):
        found, _ = read_record(manifest, read_round(layout, manifest, objs.round))
        if found is not None:
            return found
    return record


def round_outcomes(manifest: Manifest, objs: RoundObjects, head: Header | None, closed: bool
                   ) -> tuple[list[EdgeOutcome], list[Ignored]]:
    """Every contribution to a round: merged (the global's children, with weights), refused
    (the refusal objects), and the rest late (the round is closed) or pending (it is open);
    and every object ignored. ``head`` is the round's global's header, when it exists."""
    refused, ignored = read_refusals(manifest, objs)
    merged = {c.id: c for c in (head.children if head is not None else ())
              if c.sha256 is not None}
    out = [EdgeOutcome(c.id, c.sha256 or "", "merged", c.weight) for c in merged.values()]
    out += sorted((e for i, e in refused.items() if i not in merged), key=lambda e: e.id)
    for c in objs.contributions:
        if c.id in merged or c.id in refused:
            continue
        out.append(EdgeOutcome(c.id, storage.sha256(c.loc), "late" if closed else "pending"))
    return out, [*objs.ignored, *ignored]


class RoundScores(TypedDict):
    """A scored set's headline means by both definitions, as a round record keeps them."""

    frames: int
    paper: dict[str, float | None]
    dataset: dict[str, float | None]


class RoundMetrics(RoundScores):
    """The new global's scores on the cloud's logs (a round record's ``metrics``)."""

    groups: NotRequired[dict[str, RoundScores]]
    worst: NotRequired[Worst]


def _evaluate(checkpoint: Location, logs: Sequence[str], device: str, by_folder: bool,
              settings: EvalSettings) -> RoundMetrics | None:
    """The new global's metrics on the cloud's own logs (both definitions), read with the
    manifest's label space and topics; with ``by_folder``, each immediate subfolder's too
    (``groups``) and the lowest (``worst``), as `fedrc evaluate --by-folder` gives them."""
    if not logs:
        return None
    from ..applications.evaluation import evaluate
    from ..vehicle_logs.reader import Topics

    doc = evaluate(checkpoint, list(logs), settings.label_space, device=device,
                   topics=Topics(settings.image_topic, settings.mask_topic),
                   by_folder=by_folder)
    out = RoundMetrics(frames=doc["frames"], paper={k: doc["paper"][k] for k in HEADLINE},
                       dataset={k: doc["dataset"][k] for k in HEADLINE})
    if by_folder:
        out["groups"] = {name: RoundScores(frames=g["frames"],
                                           paper={k: g["paper"][k] for k in HEADLINE},
                                           dataset={k: g["dataset"][k] for k in HEADLINE})
                         for name, g in doc.get("groups", {}).items()}
        out["worst"] = doc.get("worst", {})
    return out
