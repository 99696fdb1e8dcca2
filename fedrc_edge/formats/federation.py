"""A federation's folder or bucket (formats/federation.md): where the manifest, the globals,
the edges' contributions and the round records live, and their JSON records.

Every object is written once, create-only (a no-clobber link locally, ``If-None-Match: *``
on S3), except ``CURRENT``, a hint naming the newest closed round that readers check against
the globals themselves. Nothing here decides anything: the cloud's and the edges' runners
(``cloud.runner``, ``edge.runner``) do.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from .. import bounded_json, storage
from ..errors import FedrcError
from ..storage import Location, encode_id
from .header import Signer
from .signing import CLOUD_ID, Roster, SignatureCheck, SigningKey, check_signature

FORMAT = "fedrc-federation"
VERSION = 1
MANIFEST = "manifest.json"
POINTER = "CURRENT"
MAX_SMALL = 1 << 20  # bytes of a manifest, a pointer, a refusal
MAX_RECORD = 64 << 20  # bytes of a round record (a 100,000-edge round is ~20 MB)


@dataclass(frozen=True)
class Layout:
    """Where each object of a federation lives under its root (a folder or a prefix)."""

    root: Location

    @property
    def manifest(self) -> Location:
        return storage.join(self.root, MANIFEST)

    @property
    def pointer(self) -> Location:
        return storage.join(self.root, POINTER)

    def round_folder(self, r: int) -> Location:
        return storage.join(self.root, "rounds", f"{r:06d}")

    def global_path(self, r: int) -> Location:
        """Round r's global: round 0's is the base; round r's was merged from the edges
        that trained from round r - 1's."""
        return storage.join(self.round_folder(r), "global.fedrc")

    def record_path(self, r: int) -> Location:
        return storage.join(self.round_folder(r), "record.json")

    def edges_folder(self, r: int) -> Location:
        """The contributions to round r: edge checkpoints trained from round r - 1's
        global."""
        return storage.join(self.round_folder(r), "edges")

    def edge_path(self, r: int, edge_id: str) -> Location:
        return storage.join(self.edges_folder(r), f"{encode_id(edge_id)}.fedrc")

    def refusals_folder(self, r: int) -> Location:
        return storage.join(self.round_folder(r), "refused")

    def refusal_path(self, r: int, edge_id: str) -> Location:
        return storage.join(self.refusals_folder(r), f"{encode_id(edge_id)}.json")


@dataclass(frozen=True)
class Rules:
    """How rounds close and what the cloud's merge checks (``fedrc cloud start``)."""

    quorum: int
    min_edges: int = 1
    deadline_s: float | None = None  # after the previous round closed, on the cloud's clock
    rounds: int | None = None  # the federation ends after this round
    max_update_ratio: float = 10.0
    drop_outliers: bool = False
    max_weight: float | None = None
    robust: Mapping[str, Any] | None = None  # the merge's robust rule: {"rule": ..., params}

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "quorum": self.quorum, "min_edges": self.min_edges, "deadline_s": self.deadline_s,
            "rounds": self.rounds, "max_update_ratio": self.max_update_ratio,
            "drop_outliers": self.drop_outliers, "max_weight": self.max_weight}
        if self.robust is not None:
            out["robust"] = dict(self.robust)
        return out

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> Rules:
        robust = obj.get("robust")  # optional: manifests before robust rules have none
        return cls(int(obj["quorum"]), int(obj["min_edges"]), _opt_float(obj["deadline_s"]),
                   None if obj["rounds"] is None else int(obj["rounds"]),
                   float(obj["max_update_ratio"]), bool(obj["drop_outliers"]),
                   _opt_float(obj["max_weight"]),
                   dict(robust) if isinstance(robust, Mapping) else None)


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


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

    def body(self) -> dict[str, Any]:
        """The signed part: everything but the signature."""
        return {"format": FORMAT, "version": VERSION, "created_at": self.created_at,
                "base_sha256": self.base_sha256, "rules": self.rules.to_json(),
                "roster": None if self.roster is None else dict(self.roster),
                "eval_logs": list(self.eval_logs),
                "signer": None if self.signer is None else self.signer.to_json()}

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


def parse_manifest(data: bytes, where: str) -> Manifest:
    """A manifest from its bytes, its fields checked."""
    obj = _json_object(data, where)
    if obj.get("format") != FORMAT or obj.get("version") != VERSION:
        raise FedrcError(f"{where}: not a fedrc federation manifest (format "
                         f"{obj.get('format')!r}, version {obj.get('version')!r})")
    try:
        roster = obj["roster"]
        signer = obj["signer"]
        return Manifest(str(obj["created_at"]), str(obj["base_sha256"]),
                        Rules.from_json(obj["rules"]),
                        None if roster is None else {str(k): str(v) for k, v in roster.items()},
                        tuple(str(x) for x in obj["eval_logs"]),
                        None if signer is None else Signer.from_json(signer),
                        None if obj["signature"] is None else str(obj["signature"]))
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
    """``CURRENT``: the newest closed round, its global's sha256, and when it closed (the
    cloud's clock, seconds since the epoch): a hint, checked against the globals."""

    round: int
    global_sha256: str
    closed_at: float

    def to_bytes(self) -> bytes:
        return json.dumps({"round": self.round, "global_sha256": self.global_sha256,
                           "closed_at": self.closed_at}).encode()


def read_pointer(layout: Layout) -> Pointer:
    """``CURRENT`` (one request)."""
    where = str(layout.pointer)
    data = storage.read_if_present(layout.pointer, MAX_SMALL)
    if data is None:
        raise FedrcError(f"{where}: missing; the federation was not started completely "
                         "(run fedrc cloud start again with the same base)")
    obj = _json_object(data, where)
    try:
        return Pointer(int(obj["round"]), str(obj["global_sha256"]), float(obj["closed_at"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise FedrcError(f"{where}: malformed ({exc})") from None


def write_pointer(layout: Layout, ptr: Pointer) -> None:
    """Replace ``CURRENT`` (the one object written more than once)."""
    storage.write_bytes(layout.pointer, ptr.to_bytes(), force=True)


@dataclass(frozen=True)
class EdgeOutcome:
    """One contribution to a round as its record lists it."""

    id: str
    sha256: str
    status: str  # merged | refused | late | pending
    weight: float | None = None
    reason: str | None = None  # why it was refused (one line)
    kind: str | None = None  # bad-signature, failed-claim, screened, ...

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"id": self.id, "sha256": self.sha256, "status": self.status,
                               "weight": self.weight}
        if self.reason is not None:
            out["reason"] = self.reason
            out["kind"] = self.kind
        return out

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> EdgeOutcome:
        return cls(str(obj["id"]), str(obj["sha256"]), str(obj["status"]),
                   _opt_float(obj.get("weight")), obj.get("reason"), obj.get("kind"))


@dataclass(frozen=True)
class RoundRecord:
    """A closed round: its global, when and why it closed, each contribution's outcome, and
    (with --eval-logs) the new global's metrics."""

    round: int
    global_sha256: str
    closed_at: float
    closed_by: str  # quorum | deadline
    edges: tuple[EdgeOutcome, ...]
    metrics: Mapping[str, Any] | None = None
    warnings: tuple[str, ...] = field(default=())

    def to_bytes(self) -> bytes:
        return (json.dumps({"round": self.round, "global_sha256": self.global_sha256,
                            "closed_at": self.closed_at, "closed_by": self.closed_by,
                            "edges": [e.to_json() for e in self.edges],
                            "metrics": None if self.metrics is None else dict(self.metrics),
                            "warnings": list(self.warnings)}, indent=1) + "\n").encode()

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> RoundRecord:
        return cls(int(obj["round"]), str(obj["global_sha256"]), float(obj["closed_at"]),
                   str(obj["closed_by"]), tuple(EdgeOutcome.from_json(e) for e in obj["edges"]),
                   obj.get("metrics"), tuple(obj.get("warnings") or ()))


def read_record(layout: Layout, r: int) -> RoundRecord | None:
    """Round r's record, or None before it is written."""
    path = layout.record_path(r)
    data = storage.read_if_present(path, MAX_RECORD)
    if data is None:
        return None
    try:
        return RoundRecord.from_json(_json_object(data, str(path)))
    except (KeyError, TypeError, ValueError) as exc:
        raise FedrcError(f"{path}: malformed round record ({exc})") from None


def read_refusals(layout: Layout, r: int) -> dict[str, EdgeOutcome]:
    """The contributions the cloud refused in round r so far (one object each), by the
    name of the contribution's file."""
    out = {}
    for path in storage.files(layout.refusals_folder(r), ".json"):
        data = storage.read_bytes(path, MAX_SMALL)
        try:
            e = EdgeOutcome.from_json(_json_object(data, str(path)))
        except (KeyError, TypeError, ValueError) as exc:
            raise FedrcError(f"{path}: malformed refusal ({exc})") from None
        out[storage.name(path).removesuffix(".json") + ".fedrc"] = e
    return out


def _json_object(data: bytes, where: str) -> dict[str, Any]:
    try:
        obj = bounded_json.loads(data.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise FedrcError(f"{where}: not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise FedrcError(f"{where}: not a JSON object")
    return obj
