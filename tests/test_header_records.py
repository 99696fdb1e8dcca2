"""The typed header (formats/header.py): every header a command writes goes back to its own
bytes through the records, unknown keys survive, and the one parameter rule agrees with
torch's own list of a model's parameters."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import safetensors

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import dumps_header, read_header
from fedrc_edge.formats.header import ChildRecord, Header
from fedrc_edge.models import MODELS, build_model
from fedrc_edge.strategies import is_parameter

from .helpers import header


def _text(path: Path) -> str:
    """The header's JSON text as the official safetensors reader returns it."""
    with safetensors.safe_open(str(path), "pt") as f:
        meta: dict[str, str] = f.metadata()
    return meta["fedrc"]


def _run(args: list[str]) -> None:
    assert main(args) == 0, args


def test_headers_commands_write_go_back_to_their_bytes(tmp_path: Path, example_logs: Path
                                                      ) -> None:
    """init, a signed ingest, and a merge with --base, a weight cap and a signature (every
    optional field the tool writes): records -> JSON is byte-identical to the file's."""
    _run(["keys", "new", "--out", str(tmp_path / "keys" / "k")])
    key = tmp_path / "keys" / "k.key"
    g0 = tmp_path / "g0.fedrc"
    _run(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
          "--input-size", "32x48", "--out", str(g0), "--sign-key", str(key)])
    edges = []
    for city in ("city-a", "city-b"):
        e = tmp_path / f"{city}.fedrc"
        _run(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", city,
              "--local-steps", "1", "--out", str(e), "--sign-key", str(key)])
        edges.append(e)
    g1 = tmp_path / "g1.fedrc"
    _run(["merge", *map(str, edges), "--base", str(g0), "--max-weight", "0.9",
          "--sign-key", str(key), "--out", str(g1)])
    for path in (g0, *edges, g1):
        text = _text(path)
        records = read_header(path)
        assert dumps_header(records) == text, path
        assert records.to_json() == json.loads(text)
    g1h, e1h = read_header(g1), read_header(edges[0])
    assert g1h.screening is not None and g1h.screening.measure == "update"
    assert g1h.signer is not None and all(c.uncapped_weight is not None for c in g1h.children)
    assert e1h.steps is not None and e1h.children[0].files  # the vehicle's logs, typed


def test_unknown_keys_are_kept_in_their_order() -> None:
    """A later version's (or another writer's) keys survive a read and a write, after the
    known ones, at every level: header, model, child, file record."""
    h = header()
    h["model"]["future_model_key"] = {"a": 1}
    h["children"][0]["files"] = [{"path": "v.mcap", "sha256": "1" * 64, "bytes": 640,
                                  "frames": 10, "skipped": 0, "future_file_key": True}]
    h["children"][0]["future_child_key"] = [1, 2]
    h["zz_future"] = "kept"
    h["aa_future"] = "kept too"
    back = Header.from_json(h).to_json()
    assert back == h
    assert list(back) == list(h) and list(back["model"]) == list(h["model"])
    assert list(back["children"][0]) == list(h["children"][0])
    assert list(back["children"][0]["files"][0]) == list(h["children"][0]["files"][0])


def test_absent_optional_fields_stay_absent() -> None:
    """A child without the optional fields a third-party writer may leave out is written
    back without them (None means absent, never null)."""
    c = ChildRecord("v", "vehicle", 3, 10.0, 2.0, 0.0, 1.0, 1.0)
    assert c.to_json() == {"id": "v", "kind": "vehicle", "n": 3, "mean": 10.0, "var": 2.0,
                           "distance": 0.0, "weight": 1.0, "proportion": 1.0}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_the_one_parameter_rule_is_torchs(name: str) -> None:
    """``is_parameter`` (what the edge and the cloud give the server rule and state) picks
    exactly the model's ``named_parameters``, in their order."""
    model = build_model(name, 11)
    state = model.state_dict()
    ours = [k for k, t in state.items() if is_parameter(k, t.is_floating_point())]
    assert ours == [k for k, _ in model.named_parameters()]
