"""The edge's side of a federation that runs itself (`fedrc edge run`).

``edge_step`` is one idempotent step: it finds the newest global (``CURRENT`` when the cloud
signed it, then one listing of the next round, which also shows a newer global), and if this
edge has not contributed to the round that global opened, runs the same ingest as `fedrc
ingest` from it and publishes the edge checkpoint create-only under this edge's sealed name
for that round, which nobody else can compute: two instances of one edge id race for one
name and the second is told so, and no other party can take it first. An idle step
(already contributed, waiting for the cloud) costs three small requests
(formats/federation.md).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from ..errors import FedrcError
from ..files import storage
from ..files.resumable import ResumeFolder, resumable_uploads
from ..files.storage import location
from ..formats.checkpoint import read_header
from ..formats.compressed import codec_of
from ..formats.federation import Layout, Manifest, current_round, read_manifest, read_round
from ..formats.global_delta import rebuild_global
from ..runtime.progress import ProgressSink
from .edge_round import IngestOptions, ingest


@dataclass(frozen=True)
class EdgeAction:
    """What one step did: ``contributed`` (to ``round``), ``nothing-to-do`` (contributed
    already, by this or another instance) or ``federation-ended``; one line for the log."""

    action: str
    round: int
    message: str
    path: str | None = None
    sha256: str | None = None

    def to_json(self) -> dict[str, object]:
        return {"action": self.action, "round": self.round, "message": self.message,
                "path": self.path, "sha256": self.sha256}


def edge_step(fed: str | Path, logdirs: Sequence[str | Path], opts: IngestOptions,
              progress: ProgressSink | None = None, manifest: Manifest | None = None,
              say: Callable[[str], None] | None = None) -> EdgeAction:
    """One step of edge ``opts.edge_id``. ``opts.roster`` is the cloud's key (the manifest
    and every global must be signed by it); ``manifest`` (immutable) may be passed back in
    by a caller that polls."""
    layout = Layout(location(fed))
    if manifest is None:
        manifest = read_manifest(layout)
        manifest.verify(str(layout.manifest), opts.roster)
    rules = manifest.rules
    cur = current_round(layout, manifest)
    r, base = cur.round, cur.global_loc
    me = opts.edge_id
    while True:
        if rules.rounds is not None and r >= rules.rounds:
            return EdgeAction("federation-ended", r, f"federation ended: round {r} of "
                              f"{rules.rounds} closed")
        objs = read_round(layout, manifest, r + 1)
        mine = layout.contribution_path(r + 1, me, manifest.seal_for(opts.sign_key, r + 1,
                                                                    "contribution", me))
        if objs.global_ is not None:
            r, base = r + 1, objs.global_.loc  # CURRENT is behind the globals
            continue
        if any(storage.name(c.loc) == storage.name(mine) for c in objs.contributions
               if c.id == me):
            storage.sweep_temps(mine)  # an instance killed right after publishing left one
            resume = _resume_folder(fed, opts)
            for pending in resume.all_pending() if resume is not None else []:
                pending.discard()  # published already: nothing is left to resume
            return EdgeAction("nothing-to-do", r + 1, f"round {r + 1}: edge {me} has "
                              "contributed; waiting for the cloud to close it", str(mine))
        break
    base = _local_global(layout, manifest, r, base, opts, say)
    record = rules.codec_record
    if opts.compress is None and record is not None:  # the manifest's codec, as the cloud's
        opts = replace(opts, compress=codec_of(record, str(layout.manifest)))
    found = read_header(base).round
    if found != r:
        raise FedrcError(f"{base}: is round {found}'s global under round {r}'s name; "
                         "refused (a global planted from another round)")
    storage.ensure_folder(storage.parent(mine))  # the output's writer sweeps dead temps
    resume = _resume_folder(fed, opts)
    if resume is not None:
        resumed = _resume_upload(resume, mine, r, say)
        if resumed is not None:
            return resumed
    if say is not None:
        say(f"round {r + 1}: edge {me} training from round {r}'s global")
    try:
        if resume is None:
            written = ingest(logdirs, base, mine, replace(opts, force=False), progress)
        else:
            with resumable_uploads(resume.folder):
                written = ingest(logdirs, base, mine, replace(opts, force=False), progress)
    except FedrcError:
        if storage.info(mine) is None:
            raise
        return EdgeAction("nothing-to-do", r + 1, f"round {r + 1}: another instance of edge "
                          f"{me} contributed first; this one's checkpoint was not published",
                          str(mine))
    return EdgeAction("contributed", r + 1, f"round {r + 1}: contributed {mine} (trained "
                      f"from round {r}'s global)", written.path, written.sha256)


UPLOADS = "uploads"  # in a local --state-dir: contributions whose upload may resume
GLOBALS = "globals"  # in a local --state-dir: the newest global, for the next round's delta


def _local_global(layout: Layout, manifest: Manifest, r: int, base: storage.Location,
                  opts: IngestOptions, say: Callable[[str], None] | None
                  ) -> storage.Location:
    """Where this round trains from. In a federation with a codec and a local state
    folder, a local copy of round r's global: rebuilt from the copy of round r - 1's this
    edge kept and round r's delta (formats/codecs.md §5: the cloud's global to the byte,
    or refused), else downloaded whole (an edge that missed rounds, or a round whose delta
    the cloud did not publish); only the newest copy is kept. Otherwise the global itself."""
    state = None if opts.state_dir is None else storage.local_path(location(opts.state_dir))
    if manifest.rules.codec_record is None or state is None:
        return base
    folder = state / GLOBALS
    folder.mkdir(parents=True, exist_ok=True)
    ident = manifest.identity[:16]  # another federation's copies are never taken for these
    mine = folder / f"global-{ident}-r{r:06d}.fedrc"
    prev = folder / f"global-{ident}-r{r - 1:06d}.fedrc"
    if not mine.is_file():
        delta = read_round(layout, manifest, r).delta if r > 0 else None
        how = "downloaded whole"
        if delta is not None and prev.is_file():
            try:
                rebuild_global(delta.loc, prev, mine)
                how = f"rebuilt from round {r - 1}'s and its delta ({delta.size} bytes)"
            except FedrcError as exc:  # a delta against another base: take the whole one
                how = f"downloaded whole (the delta did not rebuild it: {exc})"
        if not mine.is_file():
            storage.copy_file(base, mine)
        if say is not None:
            say(f"round {r}'s global: {how}")
    for old in folder.glob("global-*.fedrc"):
        if old != mine:
            old.unlink()
    return mine


def _resume_folder(fed: str | Path, opts: IngestOptions) -> ResumeFolder | None:
    """Where a contribution to a bucket spills and journals its upload: the edge's local
    state folder's ``uploads/`` (none without a local state folder, or for a federation
    in a folder, whose writes are local and atomic)."""
    state = None if opts.state_dir is None else storage.local_path(location(opts.state_dir))
    if state is None or storage.local_path(location(fed)) is not None:
        return None
    return ResumeFolder(state / UPLOADS)


def _resume_upload(resume: ResumeFolder, mine: storage.Location, r: int,
                   say: Callable[[str], None] | None) -> EdgeAction | None:
    """Finish this round's contribution from the upload an earlier step left (killed, or
    the store out past the retries): the parts the store holds are kept, the rest sent.
    Uploads left for any other name (a round that closed without them) are aborted."""
    target = None
    for pending in resume.all_pending():
        if pending.url == str(mine) and pending.exists():
            target = pending
        else:
            pending.discard()
    if target is None:
        return None
    sha = storage.sha256(target.spill)
    sent = storage.upload(target.spill, str(mine), False, journal=target.journal)
    target.spill.unlink(missing_ok=True)
    if say is not None:
        say(f"round {r + 1}: resumed the contribution's upload ({sent} part(s) sent)")
    return EdgeAction("contributed", r + 1, f"round {r + 1}: contributed {mine} (its "
                      f"upload resumed: {sent} part(s) sent)", str(mine), sha)
