"""Claims checked before they weigh: hand-computed figures for the pure checks, and the
attacks of issue #10 against `merge` (each refused with one line naming file and field)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
import safetensors.torch
import torch

from fedrc_edge.cli import main
from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.cloud.screening import ClaimError, check_edge_claims, screen_updates
from fedrc_edge.errors import FedrcError
from fedrc_edge.formats.checkpoint import load_all, read_header, write_checkpoint
from fedrc_edge.formats.header import Header
from fedrc_edge.maths.weight_bound import cap_weights

from .helpers import SHA0, header, model_tensors


def test_cap_weights_by_hand() -> None:
    # 0.7 capped at 0.5; its excess 0.2 goes to 0.2 and 0.1 in proportion 2:1
    assert cap_weights([0.7, 0.2, 0.1], 0.5) == pytest.approx([0.5, 0.2 + 0.4 / 3,
                                                               0.1 + 0.2 / 3], abs=1e-15)
    # a second pass: 0.6 -> 0.4 lifts 0.35 to 0.525, which is capped too; 0.05 takes the rest
    assert cap_weights([0.6, 0.35, 0.05], 0.4) == pytest.approx([0.4, 0.4, 0.2], abs=1e-15)
    assert cap_weights([0.3, 0.7], 1.0) == [0.3, 0.7]
    with pytest.raises(FedrcError, match="at least 1/3"):
        cap_weights([0.5, 0.3, 0.2], 0.3)


def test_screen_updates_by_hand() -> None:
    s = screen_updates({"parameters": {"a": 1.0, "b": 2.0, "c": 100.0}}, 10.0)
    # every edge against the lower median of all three, 2
    assert s.ratios == pytest.approx({"a": 0.5, "b": 1.0, "c": 50.0})
    assert s.outliers == ["c"]
    assert screen_updates({"parameters": {"a": 1.0}}, 10.0).outliers == []  # nothing to compare
    # two edges: the lower median is the smaller; the limit itself holds
    assert screen_updates({"parameters": {"a": 1.0, "b": 10.0}}, 10.0).outliers == []
    assert screen_updates({"parameters": {"a": 1.0, "b": 10.5}}, 10.0).outliers == ["b"]
    # two colluders of four cannot raise the lower median (the median of the others, 500.5
    # for each of them, let both through)
    s = screen_updates({"parameters": {"a": 1.0, "b": 1.2, "c": 1000.0, "d": 1000.0}}, 10.0)
    assert s.outliers == ["c", "d"] and s.groups["parameters"].yardstick == 1.2
    # two zero-update sybils cannot make the honest edge the outlier: the floor holds
    sybil = {"parameters": {"a": 0.0, "b": 0.0, "c": 3.0}}
    assert screen_updates(sybil, 10.0).outliers == ["c"]  # no floor: 1e308 x
    s = screen_updates(sybil, 10.0, {"parameters": 0.5})
    assert s.outliers == [] and s.ratios["c"] == 6.0
    # a buffer group is screened by its own yardstick, and names the group
    s = screen_updates({"parameters": {"a": 1.0, "b": 1.0, "c": 1.0},
                        "running_mean": {"a": 0.1, "b": 0.2, "c": 30.0}}, 10.0)
    assert s.outliers == ["c"] and s.reasons["c"] == ("running_mean", 150.0)


def _claims(**kw: Any) -> dict[str, Any]:
    """An edge of two vehicles whose Gaussian is their pooling, computed here by hand:
    n = 30, mean = (10*100 + 20*40)/30 = 60, var = (10/30)^2*90 + (20/30)^2*45 = 30."""
    h = header(n=30, mean=60.0, var=30.0)
    h["children"] = [
        {"id": "v1", "kind": "vehicle", "n": 10, "mean": 100.0, "var": 90.0, "frames": 10,
         "distance": 0.0, "weight": 0.5, "proportion": 1 / 3,
         "files": [{"path": "v1.mcap", "sha256": "1" * 64, "bytes": 10_000, "frames": 10,
                    "skipped": 0}]},
        {"id": "v2", "kind": "vehicle", "n": 20, "mean": 40.0, "var": 45.0, "frames": 20,
         "distance": 0.0, "weight": 0.5, "proportion": 2 / 3},
    ]
    for path, value in kw.items():
        node: Any = h
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[int(k)] if k.isdigit() else node[k]
        node[keys[-1]] = value
    return h


def test_edge_claims_by_hand() -> None:
    g = check_edge_claims("e.fedrc", Header.from_json(_claims()))
    assert (g.n, g.mean, g.var) == (30, 60.0, 30.0)
    bad = {
        "stats.n": _claims(stats={"n": 1000, "mean": 60.0, "var": 0.9}),
        "stats.mean": _claims(stats={"n": 30, "mean": 60.001, "var": 30.0}),
        "stats.var": _claims(stats={"n": 30, "mean": 60.0, "var": 30.0 * (1 + 1e-8)}),
        "children[0].frames": _claims(children__0__frames=11),
        "children[0].files": _claims(children__0__files__0__frames=9),
        "children[0].files[0].frames": _claims(children__0__files__0__bytes=639),
        "children[1].mean": _claims(children__1__mean=255.5),
        # 21675 / 20 is the most 20 images of 8-bit pixels can give (formats/checkpoint.md)
        "children[1].var": _claims(children__1__var=21675 / 20 * 1.0001),
        "children[1].id": _claims(children__1__id="v1"),
        "children[1].kind": _claims(children__1__kind="edge"),
        "children[0].n": _claims(children__0__n=10.5),
    }
    for field, h in bad.items():
        with pytest.raises(ClaimError) as info:
            check_edge_claims("e.fedrc", Header.from_json(h))
        assert info.value.field == field and str(info.value).startswith(f"e.fedrc: {field}:")
    # pooling within 1e-9 relative is accepted (JSON floats are rounded once)
    check_edge_claims("e.fedrc", Header.from_json(_claims(
        stats={"n": 30, "mean": 60.0 * (1 + 5e-10), "var": 30.0})))


def _write(tmp_path: Path, name: str, h: dict[str, Any], tensors: dict[str, torch.Tensor]
           ) -> Path:
    """An attacker's file, written by the official safetensors package (our writer would
    refuse most of these headers)."""
    p = tmp_path / name
    text = json.dumps(h, separators=(",", ":"))
    safetensors.torch.save_file(tensors, str(p), metadata={"fedrc": text})
    return p


def _refused_cli(args: list[str], capsys: pytest.CaptureFixture[str], *words: str) -> None:
    capsys.readouterr()
    assert main(args) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    for w in words:
        assert w in err[0], (w, err[0])


def test_merge_refuses_forged_claims(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                     ) -> None:
    honest = _write(tmp_path, "honest.fedrc", header(ident="b", n=20), model_tensors(2.0))
    attacks: dict[str, tuple[dict[str, Any], dict[str, torch.Tensor], str]] = {
        # n = 10^15 with one child of 10^15 frames: variance 50 is impossible for so many
        "huge-n": (header(ident="a", n=10**15), model_tensors(1.0), "stats.var"),
        "var-1e12": (header(ident="a", var=1e12), model_tensors(1.0), "var"),
        "n-vs-children": (_claims(stats={"n": 1000, "mean": 60.0, "var": 0.9}),
                          model_tensors(1.0), "stats.n"),
        "negative-running-var": (header(ident="a"), {**model_tensors(1.0), **{
            "decoder.1.1.running_var": torch.full((64,), -1e6)}}, "running variance"),
        "eleven-vs-nineteen": (header(ident="a", model={
            "name": "deeplabv3plus-tiny", "num_classes": 19, "label_space": "camvid11",
            "input_size": [64, 96]}), model_tensors(1.0, classes=19), "num_classes"),
        "unknown-model": (header(ident="a", model={
            "name": "unet-9000", "num_classes": 11, "label_space": "camvid11",
            "input_size": [64, 96]}), model_tensors(1.0), "unknown model"),
    }
    for name, (h, tensors, words) in attacks.items():
        h["id"] = "a"
        bad = _write(tmp_path, f"{name}.fedrc", h, tensors)
        out = tmp_path / f"g-{name}.fedrc"
        if name in ("eleven-vs-nineteen", "unknown-model"):
            args = ["merge", str(bad), "--out", str(out)]  # alone: models differ anyway
        else:
            args = ["merge", str(bad), str(honest), "--out", str(out)]
        _refused_cli(args, capsys, str(bad), words)
        assert not out.exists()


def test_merge_refuses_one_log_under_two_edges(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    files = [{"path": "x.mcap", "sha256": "9" * 64, "bytes": 5000, "frames": 10,
              "skipped": 0}]
    a, b = header(ident="a"), header(ident="b")
    for h in (a, b):
        h["children"][0]["files"] = files
    pa = _write(tmp_path, "a.fedrc", a, model_tensors(1.0))
    pb = _write(tmp_path, "b.fedrc", b, model_tensors(1.0))
    _refused_cli(["merge", str(pa), str(pb), "--out", str(tmp_path / "g.fedrc")], capsys,
                 "b.fedrc", "was also trained on by", "a.fedrc")
    assert main(["merge", str(pa), str(pb), "--out", str(tmp_path / "g.fedrc"),
                 "--allow-shared-logs"]) == 0


def test_header_numbers_and_types_are_checked_before_use(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    """Each of these was an internal error (exit 1) before; now one line and exit 3."""
    good = _write(tmp_path, "good.fedrc", header(ident="a"), model_tensors(1.0))
    data = good.read_bytes()
    cases = {
        "steps-string": ('"base":', '"steps":"many","base":'),
        "n-10e400": ('"n":10,', '"n":1' + "0" * 400 + ","),
        "mean-1e200": ('"mean":100.0,', '"mean":1e200,'),
        "inf": ('"mean":100.0,', '"mean":1e999,'),
        "deep": ('"base":', '"x":' + "[" * 5000 + "]" * 5000 + ',"base":'),
        "input-size": ('"input_size":[64,96]', '"input_size":[40000,40000]'),
        "newline-id": ('"id":"a"', '"id":"a\\ncity-z 999"'),
    }
    for name, (old, new) in cases.items():
        text = _replace_header(data, old, new)
        p = tmp_path / f"{name}.fedrc"
        p.write_bytes(text)
        _refused_cli(["inspect", str(p)], capsys, str(p))
        _refused_cli(["merge", str(p), "--out", str(tmp_path / "g.fedrc")], capsys, str(p))


def _replace_header(data: bytes, old: str, new: str) -> bytes:
    """Rewrite the fedrc header inside a safetensors file (JSON-escaped in __metadata__)."""
    n = int.from_bytes(data[:8], "little")
    outer = json.loads(data[8:8 + n])
    inner = outer["__metadata__"]["fedrc"]
    assert old in inner, old
    outer["__metadata__"]["fedrc"] = inner.replace(old, new, 1)
    raw = json.dumps(outer, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    return len(raw).to_bytes(8, "little") + raw + data[8 + n:]


def test_update_screening_on_the_example_logs(tmp_path: Path, example_logs: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Honest edges over three rounds are never screened; the same edge with every weight
    x1e6 is refused, or left out and recorded with --drop-outliers."""
    g = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "48x64", "--out", str(g)]) == 0
    ratios = []
    for r in (1, 2, 3):
        edges = []
        for city in ("city-a", "city-b"):
            e = tmp_path / f"{city}-r{r}.fedrc"
            assert main(["ingest", str(example_logs / city), "--base", str(g), "--edge-id",
                         city, "--out", str(e)]) == 0
            edges.append(e)
        nxt = tmp_path / f"g{r}.fedrc"
        assert main(["merge", *map(str, edges), "--base", str(g), "--out", str(nxt)]) == 0
        screening = read_header(nxt).to_json()["screening"]
        assert screening["outliers"] == [] and screening["dropped"] == []
        ratios += screening["ratios_to_median"].values()
        g_prev, g = g, nxt
    assert max(ratios) < 10
    h, tensors = load_all(edges[0])
    h = h.to_json()
    forged = {k: v * 1e6 if v.is_floating_point() else v for k, v in tensors.items()}
    bad = tmp_path / "city-a-x1e6.fedrc"
    write_checkpoint(bad, h, forged, force=True)
    out = tmp_path / "g-bad.fedrc"
    _refused_cli(["merge", str(bad), str(edges[1]), "--base", str(g_prev), "--out", str(out)],
                 capsys, str(bad), "update", "--drop-outliers")
    assert not out.exists()
    capsys.readouterr()
    assert main(["merge", str(bad), str(edges[1]), "--base", str(g_prev), "--out", str(out),
                 "--drop-outliers"]) == 0
    assert "left out screened edge(s): city-a" in capsys.readouterr().err
    h_out = read_header(out).to_json()
    assert [c["id"] for c in h_out["children"]] == ["city-b"]
    assert h_out["screening"]["dropped"] == ["city-a"]
    assert h_out["screening"]["ratios_to_median"]["city-a"] > 1e5
    _, honest = load_all(edges[1])
    _, merged = load_all(out)
    assert all(torch.equal(merged[k], honest[k]) for k in honest)  # city-b alone, weight 1


def test_max_weight_caps_and_records(tmp_path: Path) -> None:
    a = _write(tmp_path, "a.fedrc", header(ident="a", n=10, mean=100.0, var=40.0, base_sha=SHA0),
               model_tensors(1.0))
    b = _write(tmp_path, "b.fedrc", header(ident="b", n=30, mean=60.0, var=20.0),
               model_tensors(3.0))
    res = merge([a, b], tmp_path / "g.fedrc", MergeOptions(max_weight=0.6))
    kids = res.header.to_json()["children"]
    # by hand from DESIGN: the cloud Gaussian by Eq. 9, D_B by Eq. 14, weights by Eq. 15
    n, mean = 40, (10 * 100.0 + 30 * 60.0) / 40
    var = (10**2 * 40.0 + 30**2 * 20.0) / n**2

    def d_b(m: float, v: float) -> float:
        return 0.25 * (m - mean) ** 2 / (v + var) + 0.5 * math.log((v + var) /
                                                                  (2 * math.sqrt(v * var)))

    inv = [1 / d_b(100.0, 40.0), 1 / d_b(60.0, 20.0)]
    uncapped = [x / sum(inv) for x in inv]
    assert max(uncapped) > 0.6  # so the cap binds: the larger gets 0.6, the other 0.4
    w_a = 0.6 if uncapped[0] > uncapped[1] else 0.4
    assert [c["uncapped_weight"] for c in kids] == pytest.approx(uncapped, rel=1e-12)
    assert [c["weight"] for c in kids] == pytest.approx([w_a, 1 - w_a], abs=1e-15)
    _, t = load_all(tmp_path / "g.fedrc")
    expect = math.fsum([w_a * 1.0, (1 - w_a) * 3.0])
    assert torch.allclose(t["classifier.weight"], torch.full((11, 64, 1, 1), expect))


def test_merge_without_a_base_screens_parameter_norms(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Without --base the update cannot be measured, so each edge's own parameter norm is
    screened against the lower median of all: x1e6 is refused (by hand: every parameter of
    an edge is its scale, so the ratio is 1e6 / 1.5 = 6.67e5), and says which screen ran on
    stderr."""
    a = _write(tmp_path, "a.fedrc", header(ident="a", n=10, mean=100.0, var=40.0),
               model_tensors(1.0))
    b = _write(tmp_path, "b.fedrc", header(ident="b", n=30, mean=60.0, var=20.0),
               model_tensors(1.5))
    c = _write(tmp_path, "c.fedrc", header(ident="c", n=20, mean=80.0, var=30.0),
               model_tensors(1e6))
    out = tmp_path / "g.fedrc"
    _refused_cli(["merge", str(a), str(b), str(c), "--out", str(out)], capsys, str(c),
                 "parameters", "--drop-outliers")
    assert not out.exists()
    assert main(["merge", str(a), str(b), str(c), "--out", str(out), "--drop-outliers"]) == 0
    err = capsys.readouterr().err
    assert "no --base: screened each edge's parameter norm" in err
    rec = read_header(out).to_json()["screening"]
    assert rec["measure"] == "parameters" and rec["dropped"] == ["c"]
    assert rec["ratios_to_median"]["c"] == pytest.approx(1e6 / 1.5, rel=1e-4)  # f32 sums
    assert [k["id"] for k in read_header(out).to_json()["children"]] == ["a", "b"]
    capsys.readouterr()
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "g2.fedrc")]) == 0
    rec = read_header(tmp_path / "g2.fedrc").to_json()["screening"]
    assert rec["outliers"] == [] and rec["ratios_to_median"] == pytest.approx(
        {"a": 1.0, "b": 1.5}, rel=1e-4)
