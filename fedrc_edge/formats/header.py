"""The checkpoint header as typed records (formats/checkpoint.md §3).

A header is parsed into these frozen records once, after its schema check
(``checkpoint.parse_header``), and written back through one function, :meth:`Header.to_json`;
every module reads attributes, never keys. Fields the schema makes optional are ``None``
when absent and are then left out when written, so a header goes back to JSON with the keys
and the key order it was written with. Keys this version does not know (a later version's, or
another writer's) are kept in ``extra``, in their order, after the known ones.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Self

JSONValue = Any  # a value as the JSON parser returns it
Extra = tuple[tuple[str, JSONValue], ...]  # unknown keys, in the order they were read


def _extra(obj: Mapping[str, JSONValue], known: Iterable[str]) -> Extra:
    names = set(known)
    return tuple((k, v) for k, v in obj.items() if k not in names)


def _known(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls) if f.name != "extra")


def _emit(pairs: Iterable[tuple[str, JSONValue]], extra: Extra) -> dict[str, JSONValue]:
    """The JSON object of a record: its fields in order, the absent optional ones (None)
    left out, then the unknown keys it was read with."""
    out = {k: v for k, v in pairs if v is not None}
    out.update(extra)
    return out


class _Plain:
    """A record whose fields are all required JSON values (plus ``extra``): read and written
    field by field, in declaration order."""

    extra: Extra

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """From the schema-checked JSON object."""
        known = _known(cls)
        return cls(*(obj[k] for k in known), _extra(obj, known))  # type: ignore[call-arg]

    def to_json(self) -> dict[str, JSONValue]:
        """The JSON object."""
        return _emit(((k, getattr(self, k)) for k in _known(type(self))), self.extra)


@dataclass(frozen=True)
class ModelRecord:
    """``model``: which network, its classes, their label space, its input size (H, W)."""

    name: str
    num_classes: int
    label_space: str
    input_size: tuple[int, int]
    extra: Extra = ()

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """From the schema-checked JSON object."""
        h, w = obj["input_size"]
        return cls(obj["name"], obj["num_classes"], obj["label_space"], (h, w),
                   _extra(obj, _known(cls)))

    def to_json(self) -> dict[str, JSONValue]:
        """The JSON object (formats/checkpoint.md §3)."""
        return _emit((("name", self.name), ("num_classes", self.num_classes),
                      ("label_space", self.label_space), ("input_size", list(self.input_size))),
                     self.extra)


@dataclass(frozen=True)
class StrategyRecord:
    """``strategy``: the algorithm's name, weighting, tiers (absent: its default) and its
    parameters' values, in the order the strategy writes them."""

    name: str
    weighting: str
    tiers: str | None = None
    values: Extra = ()

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """From the schema-checked JSON object: every key but name, weighting and tiers is
        a parameter value."""
        return cls(obj["name"], obj["weighting"], obj.get("tiers"),
                   _extra(obj, ("name", "weighting", "tiers")))

    def to_json(self) -> dict[str, JSONValue]:
        """The JSON object (formats/strategies.md)."""
        return _emit((("name", self.name), ("weighting", self.weighting),
                      ("tiers", self.tiers)), self.values)

    def first_difference(self, rule: StrategyRecord
                         ) -> tuple[str, JSONValue | None, JSONValue | None] | None:
        """The first field (name, weighting, tiers, then each parameter, ``max_weight``
        among them) whose value here differs from ``rule``'s, with both values (None:
        absent); None when the two records are the same rules."""
        mine, theirs = self.to_json(), rule.to_json()
        for key in dict.fromkeys([*theirs, *mine]):
            if mine.get(key) != theirs.get(key) or (key in mine) != (key in theirs):
                return key, mine.get(key), theirs.get(key)
        return None


@dataclass(frozen=True)
class CodecRecord:
    """``codec``: how the file's parameter tensors are stored (formats/codecs.md §4): the
    codec's name and every parameter's value; absent means ``none``."""

    name: str
    params: Mapping[str, JSONValue] = field(default_factory=dict)
    extra: Extra = ()

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        return cls(obj["name"], dict(obj.get("params") or {}),
                   _extra(obj, ("name", "params")))

    def to_json(self) -> dict[str, JSONValue]:
        out: dict[str, JSONValue] = {"name": self.name, "params": dict(self.params)}
        out.update(self.extra)
        return out

    def text(self) -> str:
        """``NAME[:PARAM=VALUE,...]``, as ``--compress`` takes it."""
        params = ",".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.name}:{params}" if params else self.name


@dataclass(frozen=True)
class GaussianRecord(_Plain):
    """``stats``: a node's image Gaussian as it reports it (n images, mean, variance); the
    cloud checks it before it weighs (``cloud.screening``)."""

    n: int
    mean: float
    var: float
    extra: Extra = ()


@dataclass(frozen=True)
class FileRecord:
    """One log a vehicle trained on: where, its sha256 and size, the frames it yielded and
    skipped, and the damage read past (formats/checkpoint.md §3)."""

    path: str
    sha256: str
    bytes: int
    frames: int
    skipped: int
    damage: JSONValue = None
    extra: Extra = ()

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """From the schema-checked JSON object."""
        return cls(obj["path"], obj["sha256"], obj["bytes"], obj["frames"], obj["skipped"],
                   obj.get("damage"), _extra(obj, _known(cls)))

    def to_json(self) -> dict[str, JSONValue]:
        """The JSON object."""
        return _emit(((k, getattr(self, k)) for k in _FILE_FIELDS), self.extra)


_FILE_FIELDS = _known(FileRecord)


@dataclass(frozen=True)
class ChildRecord:
    """One child of a node: a vehicle of an edge, or an edge of the cloud. The first eight
    fields are required; a vehicle adds what it trained on, an edge its file's sha256."""

    id: str
    kind: str
    n: int
    mean: float
    var: float
    distance: float
    weight: float
    proportion: float
    sha256: str | None = None  # an edge's checkpoint
    uncapped_weight: float | None = None  # before --max-weight
    fedrc_weight: float | None = None
    frames: int | None = None
    skipped: int | None = None
    unlabeled: int | None = None
    steps: float | None = None
    final_loss: float | None = None
    start_loss: float | None = None  # at the start of its round, on its own frames (qffl)
    label_space: str | None = None
    label_pixels: tuple[int, ...] | None = None
    files: tuple[FileRecord, ...] | None = None
    extra: Extra = ()

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """From the schema-checked JSON object."""
        values: dict[str, Any] = {k: obj.get(k) for k in _CHILD_FIELDS}
        if values["label_pixels"] is not None:
            values["label_pixels"] = tuple(values["label_pixels"])
        if values["files"] is not None:
            values["files"] = tuple(FileRecord.from_json(f) for f in values["files"])
        return cls(**values, extra=_extra(obj, _CHILD_FIELDS))

    def to_json(self) -> dict[str, JSONValue]:
        """The JSON object."""
        def value(k: str) -> JSONValue:
            v = getattr(self, k)
            if k == "files" and v is not None:
                return [f.to_json() for f in v]
            return list(v) if k == "label_pixels" and v is not None else v
        return _emit(((k, value(k)) for k in _CHILD_FIELDS), self.extra)

    @property
    def gaussian(self) -> GaussianRecord:
        """The child's (n, mean, var) as reported."""
        return GaussianRecord(self.n, self.mean, self.var)


_CHILD_FIELDS = _known(ChildRecord)


@dataclass(frozen=True)
class BaseRef(_Plain):
    """``base``: the global checkpoint a node trained from (its sha256 and round)."""

    sha256: str
    round: int
    extra: Extra = ()


@dataclass(frozen=True)
class Signer(_Plain):
    """``signer``: who signed the file (Ed25519; formats/signing.md)."""

    algorithm: str
    public_key: str
    fingerprint: str
    extra: Extra = ()


@dataclass(frozen=True)
class InputRecord(_Plain):
    """One input of the command that wrote the file: its role, path, sha256 and size."""

    role: str
    path: str
    sha256: str
    bytes: int
    extra: Extra = ()


@dataclass(frozen=True)
class Provenance:
    """``provenance``: the tool, when, the command line and its configuration (a free-form
    object: each command records its own), the seed, torch, device and inputs."""

    tool: str
    version: str
    created_at: str
    command: str
    config: Mapping[str, JSONValue]
    seed: int | None
    torch: str
    device: str
    inputs: tuple[InputRecord, ...]
    extra: Extra = ()

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """From the schema-checked JSON object."""
        return cls(obj["tool"], obj["version"], obj["created_at"], obj["command"],
                   obj["config"], obj["seed"], obj["torch"], obj["device"],
                   tuple(InputRecord.from_json(i) for i in obj["inputs"]),
                   _extra(obj, _known(cls)))

    def to_json(self) -> dict[str, JSONValue]:
        """The JSON object (``seed`` is written even when null: the schema requires it)."""
        out: dict[str, JSONValue] = {
            "tool": self.tool, "version": self.version, "created_at": self.created_at,
            "command": self.command, "config": dict(self.config), "seed": self.seed,
            "torch": self.torch, "device": self.device,
            "inputs": [i.to_json() for i in self.inputs]}
        out.update(self.extra)
        return out

    def label_space(self) -> str | None:
        """The ``--label-space`` the writing command was given, if it recorded one."""
        value = self.config.get("label_space")
        return value if isinstance(value, str) else None


@dataclass(frozen=True)
class ScreeningRecord:
    """``screening``: what the cloud's update screen measured and decided. The schema leaves
    the object open (another writer may record less), so every field may be absent."""

    measure: str | None = None
    max_update_ratio: float | None = None
    update_norms: Mapping[str, float] | None = None
    ratios_to_median_of_others: Mapping[str, float] | None = None  # written before 0.3
    outliers: tuple[str, ...] | None = None
    dropped: tuple[str, ...] | None = None
    max_weight: float | None = None
    capped: bool | None = None
    ratios_to_median: Mapping[str, float] | None = None  # to the yardstick (lower median)
    yardstick: float | None = None
    min_update_scale: float | None = None
    buffers: Mapping[str, JSONValue] | None = None  # per buffer group: norms, yardstick, ratios
    robust: Mapping[str, JSONValue] | None = None  # the robust rule and what it decided
    held: Mapping[str, JSONValue] | None = None  # edges whose n was held to a plausible one
    extra: Extra = ()

    def ratios(self) -> Mapping[str, float]:
        """Each edge's ratio to the yardstick, whichever version wrote the record."""
        return self.ratios_to_median or self.ratios_to_median_of_others or {}

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """From the JSON object, whatever of it is there."""
        values: dict[str, Any] = {k: obj.get(k) for k in _SCREEN_FIELDS}
        for k in ("outliers", "dropped"):
            if isinstance(values[k], list):
                values[k] = tuple(values[k])
        return cls(**values, extra=_extra(obj, _SCREEN_FIELDS))

    def to_json(self) -> dict[str, JSONValue]:
        """The JSON object; ``max_weight`` is written even when null (no cap)."""
        def value(k: str) -> JSONValue:
            v = getattr(self, k)
            return list(v) if isinstance(v, tuple) else dict(v) if isinstance(v, Mapping) else v
        out = {k: value(k) for k in _SCREEN_FIELDS
               if getattr(self, k) is not None or k == "max_weight"}
        out.update(self.extra)
        return out


_SCREEN_FIELDS = _known(ScreeningRecord)


@dataclass(frozen=True)
class Header:
    """A checkpoint's whole header: what the file is (a global or an edge checkpoint, whose,
    which round), its model and strategy, its node's Gaussian and children, what it trained
    from, and who wrote and signed it (formats/checkpoint.md §3)."""

    kind: str
    id: str
    round: int
    model: ModelRecord
    strategy: StrategyRecord
    stats: GaussianRecord | None
    children: tuple[ChildRecord, ...]
    base: BaseRef | None
    provenance: Provenance
    label_pixels: tuple[int, ...] | None = None
    steps: float | None = None
    start_loss: float | None = None  # an edge's: its vehicles' start losses, frame-weighted
    signer: Signer | None = None
    screening: ScreeningRecord | None = None
    codec: CodecRecord | None = None  # absent: codec none (the tensors stored whole)
    format: str = "fedrc-checkpoint"
    version: int = 1
    extra: Extra = field(default=())

    @classmethod
    def from_json(cls, obj: Mapping[str, JSONValue]) -> Self:
        """The records of a header that has passed the schema (``checkpoint.parse_header``)."""
        hist = obj.get("label_pixels")
        return cls(
            kind=obj["kind"], id=obj["id"], round=obj["round"],
            model=ModelRecord.from_json(obj["model"]),
            strategy=StrategyRecord.from_json(obj["strategy"]),
            stats=None if obj["stats"] is None else GaussianRecord.from_json(obj["stats"]),
            children=tuple(ChildRecord.from_json(c) for c in obj["children"]),
            base=None if obj["base"] is None else BaseRef.from_json(obj["base"]),
            provenance=Provenance.from_json(obj["provenance"]),
            label_pixels=None if hist is None else tuple(hist),
            steps=obj.get("steps"), start_loss=obj.get("start_loss"),
            signer=None if obj.get("signer") is None else Signer.from_json(obj["signer"]),
            screening=None if obj.get("screening") is None
            else ScreeningRecord.from_json(obj["screening"]),
            codec=None if obj.get("codec") is None else CodecRecord.from_json(obj["codec"]),
            format=obj["format"], version=obj["version"],
            extra=_extra(obj, _HEADER_KEYS))

    def to_json(self) -> dict[str, JSONValue]:
        """The header's JSON object, the one way a header is written: the keys in the order
        of formats/checkpoint.md §3 (``stats`` and ``base`` written even when null)."""
        out: dict[str, JSONValue] = {
            "format": self.format, "version": self.version, "kind": self.kind, "id": self.id,
            "round": self.round, "model": self.model.to_json(),
            "strategy": self.strategy.to_json(),
            "stats": None if self.stats is None else self.stats.to_json(),
            "children": [c.to_json() for c in self.children]}
        if self.label_pixels is not None:
            out["label_pixels"] = list(self.label_pixels)
        out["base"] = None if self.base is None else self.base.to_json()
        if self.steps is not None:
            out["steps"] = self.steps
        if self.start_loss is not None:
            out["start_loss"] = self.start_loss
        out["provenance"] = self.provenance.to_json()
        if self.signer is not None:
            out["signer"] = self.signer.to_json()
        if self.screening is not None:
            out["screening"] = self.screening.to_json()
        if self.codec is not None:
            out["codec"] = self.codec.to_json()
        out.update(self.extra)
        return out

    @property
    def codec_name(self) -> str:
        """The codec the file's tensors are stored with (``none`` when absent)."""
        return "none" if self.codec is None else self.codec.name


_HEADER_KEYS = (*_known(Header),)
