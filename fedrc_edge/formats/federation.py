"""A federation's folder or bucket (formats/federation.md): where the manifest, the globals,
the edges' contributions and the round records live, their JSON records, and how a reader
attributes each object it finds to the one party allowed to write it.

Every object is written once, create-only (a no-clobber link locally, ``If-None-Match: *``
on S3), except ``CURRENT``, a signed hint naming the newest closed round. In a signed
federation every name a reader acts on is *sealed* by its writer (``seals``): a reader
lists a round once, keeps what verifies and lists the rest as ignored, foreign objects.
Nothing here decides anything: the cloud's and the edges' runners (``cloud.runner``,
``edge.runner``) do.
"""

from __future__ import annotations

import calendar
import hashlib
import json
import re
import time
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, NotRequired, TypedDict

from ..errors import FedrcError, UsageError
from ..files import bounded_json, storage
from ..files.storage import Listed, Location, encode_id
from .federation_rules import Rules, opt_float
from .header import Signer
from .record_metrics import check_metrics
from .seals import record_holds, seal, seal_holds, sign_record
from .signing import CLOUD_ID, Roster, SignatureCheck, SigningKey, check_signature
from .step_error import StepError

FORMAT = "fedrc-federation"
VERSION = 2
MANIFEST = "manifest.json"
POINTER = "CURRENT"
MAX_SMALL = 1 << 20  # bytes of a manifest, a pointer, a refusal
MAX_RECORD = 64 << 20  # bytes of a round record (a 100,000-edge round is ~20 MB)
MAX_IGNORED = 100  # foreign objects a record or status lists by name (all are counted)
UNSEALED = "contribution"  # the file stem of an edge's contribution in an unsigned federation


@dataclass(frozen=True)
class Layout:
    """Where each object of a federation lives under its root (a folder or a prefix). A
    ``seal`` is the writer's seal of the object (``seals``), or None in an unsigned
    federation, whose names carry none."""

    root: Location

    @property
    def manifest(self) -> Location:
        return storage.join(self.root, MANIFEST)

    @property
    def pointer(self) -> Location:
        return storage.join(self.root, POINTER)

    def round_folder(self, r: int) -> Location:
        return storage.join(self.root, "rounds", f"{r:06d}")

    def global_path(self, r: int, seal_hex: str | None) -> Location:
        """Round r's global: round 0's is the base; round r's was merged from the edges
        that trained from round r - 1's."""
        return storage.join(self.round_folder(r), _sealed("global", seal_hex, ".fedrc"))

    def record_path(self, r: int, seal_hex: str | None) -> Location:
        return storage.join(self.round_folder(r), _sealed("record", seal_hex, ".json"))

    def delta_path(self, r: int, seal_hex: str | None) -> Location:
        """Round r's global as a delta from round r - 1's (formats/codecs.md §5), beside
        the whole global, in a federation with a codec."""
        return storage.join(self.round_folder(r), _sealed("delta", seal_hex, ".fedrc"))

    def carry_path(self, r: int, seal_hex: str | None) -> Location:
        """What the cloud's encoding of round r's delta dropped (its error feedback, read
        by the cloud alone when it publishes round r + 1)."""
        return storage.join(self.round_folder(r), _sealed("carry", seal_hex, ".safetensors"))

    def refusals_path(self, r: int, digest: str, seal_hex: str | None) -> Location:
        """One object of refusals (the cloud's, named by its content's digest)."""
        return storage.join(self.round_folder(r), _sealed(f"refused.{digest}", seal_hex,
                                                          ".json"))

    def edges_folder(self, r: int) -> Location:
        """The contributions to round r: edge checkpoints trained from round r - 1's
        global, one folder per edge id."""
        return storage.join(self.round_folder(r), "edges")

    def contribution_path(self, r: int, edge_id: str, seal_hex: str | None) -> Location:
        return storage.join(self.edges_folder(r), encode_id(edge_id),
                            f"{seal_hex or UNSEALED}.fedrc")


def _sealed(stem: str, seal_hex: str | None, ext: str) -> str:
    return f"{stem}.{seal_hex}{ext}" if seal_hex else f"{stem}{ext}"


@dataclass(frozen=True)
class Manifest:
    """A federation's rules, fixed at its start: the base, how rounds close, the roster of
    keys (ids to fingerprints; ``cloud`` signs the globals and this manifest), and the logs
    the cloud scores each new global on (its own paths)."""

    created_at: str
    base_sha256: str
    rules: Rules
    roster: Mapping[str, str] | None = None
    eval_logs: tuple[str, ...] = ()
    signer: Signer | None = None
    signature: str | None = None
    keys: Mapping[str, str] | None = None  # {id: raw public key (hex)}: who seals what
    eval_by_folder: bool = False  # score each new global on each subfolder of eval_logs too
    eval: EvalSettings | None = None  # how eval_logs are read (label space, topics)
    nonce: str | None = None  # random at cloud start: this federation's identity is its own

    def body(self) -> dict[str, object]:
        """The signed part: everything but the signature. Fields a later version added
        are written only when set, so an older manifest's body (and signature) is as it
        was."""
        out: dict[str, object] = {
            "format": FORMAT, "version": VERSION, "created_at": self.created_at,
            "base_sha256": self.base_sha256, "rules": self.rules.to_json(),
            "roster": None if self.roster is None else dict(self.roster),
            "keys": None if self.keys is None else dict(self.keys),
            "eval_logs": list(self.eval_logs), "eval_by_folder": self.eval_by_folder,
            "signer": None if self.signer is None else self.signer.to_json()}
        if self.eval is not None:
            out["eval"] = self.eval.to_json()
        if self.nonce is not None:
            out["nonce"] = self.nonce
        return out

    @property
    def identity(self) -> str:
        """What every seal and cloud signature of this federation covers: the sha256 of
        ``BASE_SHA256:NONCE``, the nonce random at `cloud start`, so two federations from
        the same base and keys never accept each other's objects (formats/federation.md
        §8); the manifest's other fields are covered by its own signature. A manifest
        without a nonce (written before 2026-12-24) keeps the base's sha256, as its
        objects were sealed with it."""
        if self.nonce is None:
            return self.base_sha256
        return hashlib.sha256(f"{self.base_sha256}:{self.nonce}".encode()).hexdigest()

    @property
    def is_signed(self) -> bool:
        """A signed federation: every object is attributed by its writer's seal and
        signature; an unsigned one trusts every writer."""
        return self.signer is not None

    @property
    def started_at(self) -> float:
        """When the federation started (round 0 closed), on the cloud's clock."""
        return float(calendar.timegm(time.strptime(self.created_at, "%Y-%m-%dT%H:%M:%SZ")))

    def public_key(self, writer: str) -> str | None:
        """The raw public key (hex) that seals ``writer``'s objects: the manifest's own
        signer for the cloud, the roster's key for an edge."""
        if writer == CLOUD_ID:
            return None if self.signer is None else self.signer.public_key
        return None if self.keys is None else self.keys.get(writer)

    def seal_for(self, key: SigningKey | None, r: int, role: str, writer: str) -> str | None:
        """``writer``'s seal of its object of round r (None in an unsigned federation)."""
        if not self.is_signed:
            return None
        if key is None:
            raise UsageError(f"the federation is signed: {writer} needs --sign-key to name "
                             "what it writes")
        return seal(key, self.identity, r, role, writer)

    def seal_holds(self, seal_hex: str, r: int, role: str, writer: str) -> bool:
        public = self.public_key(writer)
        return public is not None and seal_holds(public, seal_hex, self.identity, r, role,
                                                 writer)

    def sign(self, body: Mapping[str, Any], key: SigningKey | None, role: str
             ) -> dict[str, Any]:
        """A cloud record as written: signed in a signed federation."""
        return dict(body) if not self.is_signed or key is None else sign_record(
            body, key, self.identity, role)

    def record_holds(self, obj: Mapping[str, Any], role: str) -> bool:
        """A cloud record is the cloud's (always, in an unsigned federation)."""
        public = self.public_key(CLOUD_ID)
        return not self.is_signed or (public is not None and record_holds(
            obj, public, self.identity, role))

    def to_bytes(self) -> bytes:
        return (json.dumps({**self.body(), "signature": self.signature}, indent=1) + "\n"
                ).encode()

    def digest(self) -> bytes:
        """SHA-256 of the canonical body (sorted keys, no spaces), what the signature
        covers."""
        text = json.dumps(self.body(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).digest()

    def signed(self, key: SigningKey) -> Manifest:
        """The manifest signed by ``key`` (the cloud's)."""
        unsigned = replace(self, signer=key.signer_record(), signature=None)
        return replace(unsigned, signature=key.sign_digest(unsigned.digest()).hex())

    def roster_of(self, source: str) -> Roster | None:
        """The roster the cloud checks edges against."""
        return None if self.roster is None else Roster(source, dict(self.roster))

    def verify(self, where: str, roster: Roster | None) -> None:
        """A signed manifest's signature holds; with ``roster``, it is the cloud's key."""
        try:
            sig = None if self.signature is None else bytes.fromhex(self.signature)
        except ValueError:
            raise FedrcError(f"{where}: the manifest's signature is not hex") from None
        check = check_signature(self.signer, sig, self.digest())
        if check.signed and not check.valid:
            raise FedrcError(f"{where}: the manifest's signature check failed: {check.reason}")
        if roster is not None:
            roster.check(where, CLOUD_ID, SignatureCheck(check.signed, check.fingerprint))


def _nonce(value: object) -> str:
    if not isinstance(value, str) or not re.fullmatch(r"[0-9a-f]{32,128}", value):
        raise ValueError("nonce: 32 to 128 lowercase hex digits")
    return value


@dataclass(frozen=True)
class EvalSettings:
    """How the cloud reads its evaluation logs (``--eval-logs``): the label space of their
    masks (None: each log's own metadata) and the image and mask topics."""

    label_space: str | None = None
    image_topic: str = "/camera/image"
    mask_topic: str = "/camera/labels"

    def to_json(self) -> dict[str, object]:
        return {"label_space": self.label_space, "image_topic": self.image_topic,
                "mask_topic": self.mask_topic}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> EvalSettings:
        space = obj["label_space"]
        return cls(None if space is None else str(space), str(obj["image_topic"]),
                   str(obj["mask_topic"]))


def parse_manifest(data: bytes, where: str) -> Manifest:
    """A manifest from its bytes, its fields checked."""
    obj = _json_object(data, where)
    if obj.get("format") != FORMAT or obj.get("version") != VERSION:
        raise FedrcError(f"{where}: not a fedrc federation manifest (format "
                         f"{obj.get('format')!r}, version {obj.get('version')!r})")
    try:
        roster = obj["roster"]
        signer = obj["signer"]
        keys = obj["keys"]
        return Manifest(str(obj["created_at"]), str(obj["base_sha256"]),
                        Rules.from_json(obj["rules"]),
                        None if roster is None else {str(k): str(v) for k, v in roster.items()},
                        tuple(str(x) for x in obj["eval_logs"]),
                        None if signer is None else Signer.from_json(signer),
                        None if obj["signature"] is None else str(obj["signature"]),
                        None if keys is None else {str(k): str(v) for k, v in keys.items()},
                        bool(obj.get("eval_by_folder", False)),
                        None if obj.get("eval") is None else EvalSettings.from_json(obj["eval"]),
                        None if obj.get("nonce") is None else _nonce(obj["nonce"]))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FedrcError(f"{where}: manifest field missing or malformed ({exc})") from None


def read_manifest(layout: Layout) -> Manifest:
    """The federation's manifest (refused when there is none: not a federation)."""
    data = storage.read_if_present(layout.manifest, MAX_SMALL)
    if data is None:
        raise FedrcError(f"{layout.root}: not a federation (no {MANIFEST}); start one with "
                         "fedrc cloud start")
    return parse_manifest(data, str(layout.manifest))


@dataclass(frozen=True)
class Pointer:
    """``CURRENT``: the newest closed round, its global's file name and sha256, and when it
    closed (the cloud's clock, seconds since the epoch). A hint: readers act on it only
    when the cloud signed it, and check the next round for a newer global anyway."""

    round: int
    global_name: str
    global_sha256: str
    closed_at: float

    def body(self) -> dict[str, object]:
        return {"round": self.round, "global": self.global_name,
                "global_sha256": self.global_sha256, "closed_at": self.closed_at}


def read_pointer(layout: Layout, manifest: Manifest) -> tuple[Pointer | None, Ignored | None]:
    """``CURRENT`` (one request) when it is the cloud's, else None and why it was ignored
    (a missing one is no foreign object)."""
    where = str(layout.pointer)
    data = storage.read_if_present(layout.pointer, MAX_SMALL)
    if data is None:
        return None, None
    try:
        obj = _json_object(data, where)
        ptr = Pointer(int(obj["round"]), str(obj["global"]), str(obj["global_sha256"]),
                      float(obj["closed_at"]))
    except (FedrcError, KeyError, TypeError, ValueError):
        return None, Ignored(where, "the newest closed round (CURRENT)", "malformed")
    if not manifest.record_holds(obj, "pointer"):
        return None, Ignored(where, f"round {ptr.round} is the newest closed round (CURRENT)",
                             "bad-signature")
    return ptr, None


def write_pointer(layout: Layout, manifest: Manifest, ptr: Pointer,
                  key: SigningKey | None) -> None:
    """Replace ``CURRENT`` (the one object written more than once), signed."""
    doc = manifest.sign(ptr.body(), key, "pointer")
    storage.write_bytes(layout.pointer, json.dumps(doc).encode(), force=True)


class IgnoredDoc(TypedDict):
    """An ignored object as `fedrc status` and the round records list it."""

    path: str
    claims: str
    why: str  # always "foreign-object"
    kind: str


class OutcomeDoc(TypedDict):
    """A contribution's outcome as `fedrc status` and the round records list it."""

    id: str
    sha256: str
    status: str
    weight: float | None
    reason: NotRequired[str]
    kind: NotRequired[str | None]


@dataclass(frozen=True)
class Ignored:
    """An object a reader found and did not act on: where, what it claims to be, and the
    kind of why (``bad-seal``, ``bad-signature``, ``unknown-name``, ``not-in-roster``,
    ``over-cap``, ``malformed``)."""

    path: str
    claims: str
    kind: str

    def to_json(self) -> IgnoredDoc:
        return IgnoredDoc(path=self.path, claims=self.claims, why="foreign-object",
                          kind=self.kind)

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> Ignored:
        return cls(str(obj["path"]), str(obj["claims"]), str(obj["kind"]))


@dataclass(frozen=True)
class EdgeOutcome:
    """One contribution to a round as its record lists it."""

    id: str
    sha256: str
    status: str  # merged | refused | late | pending
    weight: float | None = None
    reason: str | None = None  # why it was refused (one line)
    kind: str | None = None  # bad-signature, failed-claim, screened, ...

    def to_json(self) -> OutcomeDoc:
        out = OutcomeDoc(id=self.id, sha256=self.sha256, status=self.status,
                         weight=self.weight)
        if self.reason is not None:
            out["reason"] = self.reason
            out["kind"] = self.kind
        return out

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> EdgeOutcome:
        return cls(str(obj["id"]), str(obj["sha256"]), str(obj["status"]),
                   opt_float(obj.get("weight")), obj.get("reason"), obj.get("kind"))


@dataclass(frozen=True)
class RoundRecord:
    """A closed round: its global, when and why it closed, each contribution's outcome,
    the foreign objects the cloud ignored (the first ``MAX_IGNORED``, and how many), and
    (with --eval-logs) the new global's metrics."""

    round: int
    global_sha256: str
    closed_at: float
    closed_by: str  # quorum | deadline
    edges: tuple[EdgeOutcome, ...]
    metrics: Mapping[str, Any] | None = None
    warnings: tuple[str, ...] = field(default=())
    ignored: tuple[Ignored, ...] = field(default=())
    ignored_count: int = 0
    eval_error: StepError | None = None  # the evaluation failed: no metrics, and why

    def body(self) -> dict[str, object]:
        out: dict[str, object] = {
            "round": self.round, "global_sha256": self.global_sha256,
            "closed_at": self.closed_at, "closed_by": self.closed_by,
            "edges": [e.to_json() for e in self.edges],
            "metrics": None if self.metrics is None else dict(self.metrics),
            "warnings": list(self.warnings),
            "ignored": [i.to_json() for i in self.ignored],
            "ignored_count": self.ignored_count}
        if self.eval_error is not None:
            out["eval_error"] = self.eval_error.to_json()
        return out

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> RoundRecord:
        err = obj.get("eval_error")
        return cls(int(obj["round"]), str(obj["global_sha256"]), float(obj["closed_at"]),
                   str(obj["closed_by"]), tuple(EdgeOutcome.from_json(e) for e in obj["edges"]),
                   check_metrics(obj.get("metrics")), tuple(obj.get("warnings") or ()),
                   tuple(Ignored.from_json(i) for i in obj.get("ignored") or ()),
                   int(obj.get("ignored_count") or 0),
                   None if err is None else StepError.from_json(err))


def write_record(layout: Layout, manifest: Manifest, record: RoundRecord,
                 key: SigningKey | None) -> bool:
    """Round r's record, create-only under the cloud's sealed name; False when one is
    there."""
    path = layout.record_path(record.round, manifest.seal_for(key, record.round, "record",
                                                              CLOUD_ID))
    doc = manifest.sign(record.body(), key, "record")
    return storage.create_only(path, (json.dumps(doc, indent=1) + "\n").encode())


def write_refusals(layout: Layout, manifest: Manifest, r: int,
                   refused: list[EdgeOutcome], key: SigningKey | None) -> None:
    """Every refusal of round r so far as one object (create-only; named by its content,
    so a step redone after a kill writes the same object again, a no-op)."""
    body = {"round": r, "refused": [e.to_json() for e in sorted(refused, key=lambda e: e.id)]}
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]
    path = layout.refusals_path(r, digest, manifest.seal_for(key, r, "refused", CLOUD_ID))
    storage.ensure_folder(layout.round_folder(r))
    storage.create_only(path, json.dumps(manifest.sign(body, key, "refused")).encode())


@dataclass(frozen=True)
class Contribution:
    """An edge's contribution to a round as the listing shows it: whose (the id its
    folder names), where, and its size."""

    id: str
    loc: Location
    size: int


@dataclass(frozen=True)
class RoundObjects:
    """What one listing of a round's folder holds that its readers may act on: the
    cloud's global, record and refusals (sealed by the cloud), one contribution per edge
    (sealed by that edge, at most ``rules.max_contributions``), and every other object,
    ignored."""

    round: int
    global_: Listed | None
    record: Listed | None
    refusals: tuple[Listed, ...]
    contributions: tuple[Contribution, ...]
    ignored: tuple[Ignored, ...]
    delta: Listed | None = None  # the global as a delta from the round before (a codec's)
    carry: Listed | None = None  # the cloud's error feedback (read by the cloud alone)


@dataclass(frozen=True)
class RoundBytes:
    """What a round moves, from its listing alone (issue 46): its contributions' bytes
    (what the edges uploaded), its global whole, its delta when the cloud published one,
    and what an edge that holds the round before's global downloads of it."""

    up: int
    global_bytes: int | None
    delta_bytes: int | None

    @property
    def down_per_edge(self) -> int | None:
        return self.delta_bytes if self.delta_bytes is not None else self.global_bytes

    def to_json(self) -> dict[str, int | None]:
        return {"up": self.up, "global": self.global_bytes, "delta": self.delta_bytes,
                "down_per_edge": self.down_per_edge}


def round_bytes(objs: RoundObjects) -> RoundBytes:
    return RoundBytes(sum(c.size for c in objs.contributions),
                      None if objs.global_ is None else objs.global_.size,
                      None if objs.delta is None else objs.delta.size)


def read_round(layout: Layout, manifest: Manifest, r: int) -> RoundObjects:
    """Round r's objects from one listing of its folder: names parsed and seals checked,
    nothing read."""
    found = _RoundSort(manifest, r)
    for entry in storage.listing(layout.round_folder(r)):
        found.add(entry)
    return found.result()


class _RoundSort:
    """Sorts a round's listing into the objects readers act on and the ignored ones."""

    def __init__(self, manifest: Manifest, r: int) -> None:
        self.manifest, self.r = manifest, r
        self.globals: list[Listed] = []
        self.records: list[Listed] = []
        self.refusals: list[Listed] = []
        self.deltas: list[Listed] = []
        self.carries: list[Listed] = []
        self.edges: dict[str, Contribution] = {}
        self.ignored: list[Ignored] = []
        self.ids = {encode_id(i): i for i in (manifest.keys or {}) if i != CLOUD_ID}

    def add(self, e: Listed) -> None:
        parts = e.rel.split("/")
        if len(parts) == 1:
            self._cloud_object(e)
        elif len(parts) == 3 and parts[0] == "edges":
            self._contribution(e, parts[1], parts[2])
        else:
            self._ignore(e, "an object the layout does not name", "unknown-name")

    def _cloud_object(self, e: Listed) -> None:
        for role, ext, into in (("global", ".fedrc", self.globals),
                                ("record", ".json", self.records),
                                ("refused", ".json", self.refusals),
                                ("delta", ".fedrc", self.deltas),
                                ("carry", ".safetensors", self.carries)):
            if not (e.rel.startswith(role + ".") or e.rel == role + ext) \
                    or not e.rel.endswith(ext):
                continue
            pieces = e.rel[: -len(ext)].split(".")
            seal_hex = pieces[-1] if self.manifest.is_signed and len(pieces) > 1 else None
            plain = len(pieces) == (2 if role == "refused" else 1)
            sealed = len(pieces) == (3 if role == "refused" else 2)
            what = f"the {role} of round {self.r}"
            if self.manifest.is_signed and not sealed:
                return self._ignore(e, what, "bad-seal")
            if not self.manifest.is_signed and not plain:
                return self._ignore(e, what, "unknown-name")
            if seal_hex is not None and not self.manifest.seal_holds(seal_hex, self.r, role,
                                                                     CLOUD_ID):
                return self._ignore(e, what, "bad-seal")
            into.append(e)
            return None
        return self._ignore(e, "an object the layout does not name", "unknown-name")

    def _contribution(self, e: Listed, folder: str, file: str) -> None:
        if self.manifest.is_signed:
            ident = self.ids.get(folder)
            what = f"a contribution of {ident or urllib.parse.unquote(folder)!r} to round " \
                   f"{self.r}"
            if ident is None:
                return self._ignore(e, what, "not-in-roster")
            seal_hex = file.removesuffix(".fedrc")
            if not file.endswith(".fedrc") or not self.manifest.seal_holds(
                    seal_hex, self.r, "contribution", ident):
                return self._ignore(e, what, "bad-seal")
        else:
            ident = urllib.parse.unquote(folder)
            what = f"a contribution of {ident!r} to round {self.r}"
            if file != f"{UNSEALED}.fedrc":
                return self._ignore(e, what, "unknown-name")
        if ident in self.edges:
            return None  # a second sealed name of one edge: only its writer could make it
        self.edges[ident] = Contribution(ident, e.loc, e.size)
        return None

    def _ignore(self, e: Listed, claims: str, kind: str) -> None:
        self.ignored.append(Ignored(str(e.loc), claims, kind))

    def result(self) -> RoundObjects:
        edges = sorted(self.edges.values(), key=lambda c: c.id)
        cap = self.manifest.rules.max_contributions
        for c in edges[cap:]:
            self.ignored.append(Ignored(str(c.loc), f"a contribution of {c.id!r} to round "
                                        f"{self.r}", "over-cap"))
        return RoundObjects(self.r, self.globals[0] if self.globals else None,
                            self.records[0] if self.records else None,
                            tuple(self.refusals), tuple(edges[:cap]),
                            tuple(sorted(self.ignored, key=lambda i: (i.kind == "unknown-name",
                                                                       i.path))),
                            self.deltas[0] if self.deltas else None,
                            self.carries[0] if self.carries else None)


def read_record(manifest: Manifest, objs: RoundObjects) -> tuple[RoundRecord | None,
                                                                 Ignored | None]:
    """A round's record when its listing holds one the cloud signed; else None, and why
    the one there was ignored."""
    if objs.record is None:
        return None, None
    where = str(objs.record.loc)
    try:
        obj = _json_object(storage.read_bytes(objs.record.loc, MAX_RECORD), where)
        record = RoundRecord.from_json(obj)
    except (FedrcError, KeyError, TypeError, ValueError):
        return None, Ignored(where, f"the record of round {objs.round}", "malformed")
    if not manifest.record_holds(obj, "record") or record.round != objs.round:
        return None, Ignored(where, f"the record of round {objs.round}", "bad-signature")
    return record, None


def read_refusals(manifest: Manifest, objs: RoundObjects
                  ) -> tuple[dict[str, EdgeOutcome], list[Ignored]]:
    """The contributions the cloud refused in a round so far, by edge id (the union of its
    refusal objects), and the refusal objects ignored."""
    out: dict[str, EdgeOutcome] = {}
    ignored = []
    for entry in objs.refusals:
        where = str(entry.loc)
        try:
            obj = _json_object(storage.read_bytes(entry.loc, MAX_RECORD), where)
            outcomes = [EdgeOutcome.from_json(e) for e in obj["refused"]]
            fits = manifest.record_holds(obj, "refused") and int(obj["round"]) == objs.round
        except (FedrcError, KeyError, TypeError, ValueError):
            ignored.append(Ignored(where, f"refusals of round {objs.round}", "malformed"))
            continue
        if not fits:
            ignored.append(Ignored(where, f"refusals of round {objs.round}", "bad-signature"))
            continue
        out.update((e.id, e) for e in outcomes)
    return out, ignored


@dataclass(frozen=True)
class Current:
    """The newest closed round a reader may act on: its number, its global (where, and the
    sha256 the signed hint gave, when it gave one) and when it closed, and what was
    ignored on the way (a foreign ``CURRENT``)."""

    round: int
    global_loc: Location
    global_sha256: str | None
    closed_at: float
    ignored: tuple[Ignored, ...] = ()


def current_round(layout: Layout, manifest: Manifest, limit: int = 100_000) -> Current:
    """From ``CURRENT`` when the cloud signed it (one request); else (missing, unsigned,
    forged) from the rounds' folders, walked from round 0 while each has the cloud's
    global (one listing a round, at most ``limit``). A hint can never end, skip or rewind
    the federation: an old genuine one is only behind, and every step looks for the next
    round's global before acting."""
    ptr, ignored = read_pointer(layout, manifest)
    if ptr is not None:
        return Current(ptr.round, storage.join(layout.round_folder(ptr.round),
                                               storage.name(ptr.global_name)),
                       ptr.global_sha256, ptr.closed_at)
    last: Current | None = None
    for r in range(limit):
        objs = read_round(layout, manifest, r)
        if objs.global_ is None:
            break
        record, _ = read_record(manifest, objs) if r else (None, None)
        closed = record.closed_at if record is not None else manifest.started_at
        last = Current(r, objs.global_.loc, None if r else manifest.base_sha256, closed,
                       () if ignored is None else (ignored,))
    if last is None:
        raise FedrcError(f"{layout.root}: round 0's global is missing; the federation was "
                         "not started completely (run fedrc cloud start again with the "
                         "same base)")
    return last


def _json_object(data: bytes, where: str) -> dict[str, Any]:
    try:
        obj = bounded_json.loads(data.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise FedrcError(f"{where}: not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise FedrcError(f"{where}: not a JSON object")
    return obj
