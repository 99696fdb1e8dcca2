"""`.fedrc` files: safetensors container, header schema, bounds, atomic writes."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
import safetensors.torch
import torch

import fedrc_edge
from fedrc_edge.errors import FedrcError
from fedrc_edge.files.atomic import sha256_file
from fedrc_edge.formats.checkpoint import (
    load_state_dict,
    open_checkpoint,
    read_header,
    schema,
    validate_header,
    write_checkpoint,
)
from fedrc_edge.formats.safetensors_io import SafetensorsFile
from fedrc_edge.models import build_model

from .helpers import header, model_tensors

ROOT = Path(__file__).resolve().parents[1]


def _tensors() -> dict[str, torch.Tensor]:
    return {"a.weight": torch.arange(12, dtype=torch.float32).reshape(3, 4),
            "a.num_batches_tracked": torch.tensor(5, dtype=torch.int64),
            "b": torch.ones(2, dtype=torch.bfloat16), "empty": torch.zeros(0)}


def test_roundtrip_and_official_reader(tmp_path: Path) -> None:
    p = tmp_path / "x.fedrc"
    sha = write_checkpoint(p, header(), _tensors(), force=False).sha256
    assert sha == sha256_file(p)
    official = safetensors.torch.load_file(str(p))
    for k, v in _tensors().items():
        assert torch.equal(official[k], v)
    with safetensors.safe_open(str(p), "pt") as f:
        meta = f.metadata()
    assert set(meta) == {"fedrc"}
    assert json.loads(meta["fedrc"]) == read_header(p).to_json()


def test_reads_files_from_the_official_writer(tmp_path: Path) -> None:
    p = tmp_path / "y.fedrc"
    safetensors.torch.save_file(_tensors(), str(p), metadata={"fedrc": json.dumps(header())})
    with open_checkpoint(p) as ck:
        for k, v in _tensors().items():
            assert torch.equal(ck.read(k), v)


def test_never_overwrites_without_force(tmp_path: Path) -> None:
    p = tmp_path / "x.fedrc"
    write_checkpoint(p, header(), _tensors(), force=False)
    before = p.read_bytes()
    with pytest.raises(FedrcError, match="--force"):
        write_checkpoint(p, header(ident="other"), _tensors(), force=False)
    assert p.read_bytes() == before
    write_checkpoint(p, header(ident="other"), _tensors(), force=True)
    assert read_header(p).to_json()["id"] == "other"
    assert [q.name for q in tmp_path.iterdir()] == ["x.fedrc"]  # no temp files left


def test_schema_is_the_published_one() -> None:
    published = json.loads((ROOT / "formats" / "checkpoint.schema.json").read_text())
    assert published == schema()


def test_design_fields_are_enough(tmp_path: Path) -> None:
    """The schema requires exactly DESIGN §5's fields ("more are welcome"): a header of
    those alone, plus a field no version knows, is written, read back and kept."""
    design = {"format", "version", "kind", "id", "round", "model", "strategy", "stats",
              "children", "base", "provenance"}  # DESIGN §5, by hand
    assert set(schema()["required"]) == design
    assert set(schema()["properties"]["model"]["required"]) == {
        "name", "num_classes", "label_space", "input_size"}
    h = header()
    h["children"][0].pop("frames")  # optional: DESIGN's children have no frames
    assert set(h) == design
    h["extra_field"] = {"anything": 1}
    path = tmp_path / "e.fedrc"
    write_checkpoint(path, h, model_tensors(1.0), force=False)
    back = read_header(path).to_json()
    assert back["extra_field"] == {"anything": 1} and "frames" not in back["children"][0]


@pytest.mark.parametrize("mutate, where", [
    (lambda h: h.pop("provenance"), r"\(top\)"),
    (lambda h: h.update(kind="vehicle"), "kind"),
    (lambda h: h.update(version=2), "version"),
    (lambda h: h["children"][0].update(weight=1.5), "children/0/weight"),
    (lambda h: h["stats"].update(var=0), "stats"),
    (lambda h: h.update(base={"sha256": "xyz", "round": 0}), "base"),
])
def test_header_failures_name_the_place(mutate: object, where: str) -> None:
    h = header()
    mutate(h)  # type: ignore[operator]
    with pytest.raises(FedrcError, match="fails the schema at " + where):
        validate_header(h, "h")


def _headers_good_and_bad() -> list[dict[str, object]]:
    """Headers the schema accepts (the helpers' edge, a global, extra fields) and refuses
    (a missing field, wrong types, out-of-range numbers, a bad sha256, a control
    character in an id)."""
    good = [header(), header(kind="global", ident="cloud"), {**header(), "extra": [1, 2]}]
    g0 = header(kind="global", ident="cloud")
    g0.update(round=0, base=None, stats=None, children=[])
    good.append(g0)
    bad = []
    for mutate in (lambda h: h.pop("provenance"), lambda h: h.update(kind="vehicle"),
                   lambda h: h.update(version=2), lambda h: h.update(round=-1),
                   lambda h: h.update(id="a\x01b"), lambda h: h["stats"].update(var=0),
                   lambda h: h["children"][0].update(weight=1.5),
                   lambda h: h["children"][0].update(n="10"),
                   lambda h: h.update(base={"sha256": "A" * 64, "round": 0}),
                   lambda h: h["model"].pop("num_classes")):
        h = header()
        mutate(h)
        bad.append(h)
    return good + bad


def test_the_shipped_validator_is_this_schema_compiled() -> None:
    """``checkpoint_validator`` (the schema compiled ahead, so no command compiles it at
    start-up) records this schema's sha256 (else: run scripts/compile_schema.py), and it
    accepts and refuses as jsonschema, the reference implementation, judges by the schema
    itself."""
    import hashlib

    import fastjsonschema
    import jsonschema

    from fedrc_edge.formats import checkpoint_validator

    text = (ROOT / "fedrc_edge" / "schemas" / "checkpoint.schema.json").read_bytes()
    assert checkpoint_validator.SCHEMA_SHA256 == hashlib.sha256(text).hexdigest(), \
        "the schema changed: run scripts/compile_schema.py"
    reference = jsonschema.Draft202012Validator(json.loads(text))
    cases = _headers_good_and_bad()
    verdicts = []
    for h in cases:
        try:
            checkpoint_validator.validate(h)
            verdicts.append(True)
        except fastjsonschema.JsonSchemaValueException:
            verdicts.append(False)
    assert verdicts == [reference.is_valid(h) for h in cases]
    assert verdicts.count(True) == 4


def test_a_validator_of_another_schema_is_not_used(monkeypatch: pytest.MonkeyPatch) -> None:
    """Were the shipped validator stale, the schema is compiled at start-up instead."""
    from fedrc_edge.formats import checkpoint, checkpoint_validator

    monkeypatch.setattr(checkpoint_validator, "SCHEMA_SHA256", "0" * 64)
    checkpoint._compiled_schema.cache_clear()
    try:
        validate = checkpoint._compiled_schema()
        assert validate is not checkpoint_validator.validate
        bad = header()
        bad.update(kind="vehicle")
        with pytest.raises(FedrcError, match="fails the schema at kind"):
            validate_header(bad, "h")
        validate_header(header(), "h")
    finally:
        checkpoint._compiled_schema.cache_clear()


def _raw_file(path: Path, header_bytes: bytes, data: bytes = b"") -> Path:
    path.write_bytes(struct.pack("<Q", len(header_bytes)) + header_bytes + data)
    return path


@pytest.mark.parametrize("content, message", [
    (b"", "too short"),
    (struct.pack("<Q", 2**40) + b"{}", "header length"),
    (struct.pack("<Q", 4) + b"[1]x", "bad header"),
])
def test_bounds_on_garbage(tmp_path: Path, content: bytes, message: str) -> None:
    p = tmp_path / "bad.fedrc"
    p.write_bytes(content)
    with pytest.raises(FedrcError, match=message):
        SafetensorsFile(p)


def test_offsets_outside_the_file_are_refused(tmp_path: Path) -> None:
    h = json.dumps({"t": {"dtype": "F32", "shape": [1000], "data_offsets": [0, 4000]}})
    p = _raw_file(tmp_path / "b.fedrc", h.encode(), b"\0" * 16)
    with pytest.raises(FedrcError, match="outside the file"):
        SafetensorsFile(p)
    h = json.dumps({"t": {"dtype": "F32", "shape": [3], "data_offsets": [0, 16]}})
    p = _raw_file(tmp_path / "c.fedrc", h.encode(), b"\0" * 16)
    with pytest.raises(FedrcError, match="does not match its shape"):
        SafetensorsFile(p)


def test_not_a_fedrc_file(tmp_path: Path) -> None:
    p = tmp_path / "plain.safetensors"
    safetensors.torch.save_file(_tensors(), str(p))
    with pytest.raises(FedrcError, match="not a .fedrc checkpoint"):
        open_checkpoint(p)


def test_non_finite_header_numbers_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "n.fedrc"
    text = json.dumps(header()).replace('"mean": 100.0', '"mean": NaN', 1)
    safetensors.torch.save_file(_tensors(), str(p), metadata={"fedrc": text})
    with pytest.raises(FedrcError, match="non-finite"):
        open_checkpoint(p)


def test_one_call_state_dict(tmp_path: Path) -> None:
    model = build_model("deeplabv3plus-tiny", 11)
    tensors = dict(model.state_dict())
    tensors["__fedrc__.v.classifier.weight"] = torch.zeros_like(tensors["classifier.weight"])
    p = tmp_path / "m.fedrc"
    write_checkpoint(p, header(), tensors, force=False)
    fresh = build_model("deeplabv3plus-tiny", 11)
    fresh.load_state_dict(fedrc_edge.load_state_dict(p))  # strict: no state tensors leak in
    for k, v in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v)
    assert load_state_dict is fedrc_edge.load_state_dict


def test_byte_ranges_are_checked_whoever_owns_the_buffer(tmp_path: Path) -> None:
    """A range read into a fresh buffer or into the caller's: backwards or past the tensor's
    end is refused, a valid one gives the bytes the official writer wrote there."""
    p = tmp_path / "t.safetensors"
    t = torch.arange(6, dtype=torch.float32)
    safetensors.torch.save_file({"t": t}, str(p))
    with SafetensorsFile(p) as f:
        info = f.by_name["t"]
        assert bytes(f.read_bytes(info, 4, 12)) == t.numpy().tobytes()[4:12]
        view = memoryview(bytearray(8))
        assert bytes(f.read_into(info, 16, view)) == t.numpy().tobytes()[16:24]
        for bad in (lambda: f.read_bytes(info, 12, 4), lambda: f.read_bytes(info, 0, 28),
                    lambda: f.read_into(info, 20, memoryview(bytearray(8)))):
            with pytest.raises(FedrcError, match="byte range outside tensor 't'"):
                bad()
