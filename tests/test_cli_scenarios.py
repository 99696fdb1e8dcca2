"""Replays the golden command scenarios in cli/scenarios against the real CLI.

What a scenario's golden output holds exactly and what within a tolerance is the scenario
file's own statement (cli/scenarios/README.md): values that come out of training are
compared with the relative tolerance the file names, everything else exactly. The suite
also runs these scenarios under other numeric set-ups (``.ci/run``: no vector kernels, one
thread), which round training's floats differently.

Set FEDRC_UPDATE_GOLDEN=1 to rewrite cli/golden/ after a deliberate change.
"""

from __future__ import annotations

import fnmatch
import io
import json
import math
import os
import re
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from fedrc_edge.cli import main

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "cli" / "scenarios").glob("*.json"))
GOLDEN = ROOT / "cli" / "golden"
VOLATILE = {"created_at", "torch", "version", "command", "final_loss", "device", "loss"}
HEX64 = re.compile(r"^[0-9a-f]{64}$")


def _normalise(obj: Any, subs: dict[str, str]) -> Any:
    if isinstance(obj, dict):
        out = {}
        # a checkpoint's size depends on the length of the paths its header records
        sized = str(obj.get("path", "")).endswith(".fedrc")
        for k, v in obj.items():
            if k in VOLATILE or (sized and k == "bytes"):
                out[k] = f"<{k}>"
            elif k == "sha256" and isinstance(v, str):
                assert HEX64.match(v), v
                out[k] = "<sha256>"
            else:
                out[k] = _normalise(v, subs)
        return out
    if isinstance(obj, list):
        return [_normalise(v, subs) for v in obj]
    if isinstance(obj, str):
        for real, token in subs.items():
            obj = obj.replace(real, token)
        return obj
    if isinstance(obj, float):
        return float(f"{obj:.12g}")  # golden numbers to 12 significant digits
    return obj


@dataclass(frozen=True)
class Tolerance:
    """A scenario's ``toleranced`` entry: dotted paths (``fnmatch`` patterns, ``[i]`` for a
    list's items) whose numbers may differ from the golden file by ``rel`` relative."""

    rel: float = 0.0
    paths: tuple[str, ...] = ()

    @classmethod
    def from_json(cls, obj: Any) -> Tolerance:
        if obj is None:
            return cls()
        rel = float(obj["rel"])
        assert 0 < rel < 1e-2, f"a tolerance of {rel} would hide real changes"
        return cls(rel, tuple(obj["paths"]))

    def covers(self, path: str) -> bool:
        return any(fnmatch.fnmatchcase(path, p) for p in self.paths)


def _differences(got: Any, want: Any, tol: Tolerance, path: str = "") -> list[str]:
    """Where ``got`` differs from ``want``: exactly, except numbers at toleranced paths."""
    if isinstance(want, dict) and isinstance(got, dict):
        if set(got) != set(want):
            return [f"{path or '.'}: keys {sorted(set(got) ^ set(want))} differ"]
        return [d for k in sorted(want)
                for d in _differences(got[k], want[k], tol, f"{path}.{k}" if path else k)]
    if isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            return [f"{path}: {len(got)} items, golden {len(want)}"]
        return [d for i, (g, w) in enumerate(zip(got, want, strict=True))
                for d in _differences(g, w, tol, f"{path}[{i}]")]
    numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (got, want))
    if numbers and tol.covers(path):
        if math.isclose(got, want, rel_tol=tol.rel, abs_tol=0.0):
            return []
        return [f"{path}: {got!r}, golden {want!r} (beyond rel {tol.rel:g})"]
    if got != want or type(got) is not type(want):
        return [f"{path}: {got!r}, golden {want!r}"]
    return []


def _keys(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _keys(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_keys(obj[0])] if obj else []
    return type(obj).__name__


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_scenario(scenario: Path, tmp_path: Path, example_logs: Path,
                  monkeypatch: pytest.MonkeyPatch) -> None:
    spec = json.loads(scenario.read_text())
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1767225600")
    subs = {str(tmp_path): "$TMP", str(example_logs): "$EXAMPLES"}
    update = os.environ.get("FEDRC_UPDATE_GOLDEN") == "1"
    tol = Tolerance.from_json(spec.get("toleranced"))
    for step in spec["steps"]:
        args = [a.replace("$TMP", str(tmp_path)).replace("$EXAMPLES", str(example_logs))
                for a in step["run"]]
        out, err = io.StringIO(), io.StringIO()
        with redirect_stdout(out), redirect_stderr(err):
            code = main(args)
        where = f"{scenario.stem}/{step['name']}"
        assert code == step["exit"], f"{where}: exit {code}, stderr {err.getvalue()}"
        if code in (2, 3) and "stderr" in step:
            # progress lines may come first (stderr is no terminal here); the failure itself
            # is one line, the last, and nothing else looks like an error or a traceback
            lines = [ln for ln in err.getvalue().strip().splitlines()
                     if not ln.startswith("fedrc ")]
            assert len(lines) == 1, f"{where}: expected one error line, got {lines}"
            assert _normalise(lines[0], subs) == step["stderr"]
        if code == 3:
            assert "Traceback" not in err.getvalue()
        if step.get("golden"):
            doc = json.loads(out.getvalue())
            got = _keys(doc) if step["golden"] == "keys" else _normalise(doc, subs)
            path = GOLDEN / scenario.stem / f"{step['name']}.json"
            if update:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(got, indent=2, sort_keys=True) + "\n")
            expected = json.loads(path.read_text())
            diffs = _differences(got, expected, tol)
            assert not diffs, f"{where}: output differs from {path}:\n" + "\n".join(diffs)


def test_golden_comparison_is_exact_outside_the_toleranced_paths() -> None:
    tol = Tolerance(1e-5, ("a.norms.*",))
    want = {"a": {"norms": {"x": 61.8562746933}, "weight": 0.678423723828}, "ids": ["x"]}
    near = {"a": {"norms": {"x": 61.8562700488}, "weight": 0.678423723828}, "ids": ["x"]}
    assert _differences(near, want, tol) == []  # 7.5e-8 relative: another CPU's rounding
    far = {"a": {"norms": {"x": 61.87}, "weight": 0.678423723828}, "ids": ["x"]}
    assert _differences(far, want, tol) == ["a.norms.x: 61.87, golden 61.8562746933 "
                                            "(beyond rel 1e-05)"]
    moved = {"a": {"norms": {"x": 61.8562746933}, "weight": 0.678423723829}, "ids": ["x"]}
    assert _differences(moved, want, tol) == ["a.weight: 0.678423723829, golden 0.678423723828"]
    renamed = {"a": {"norms": {"y": 61.8562746933}, "weight": 0.678423723828}, "ids": ["x"]}
    assert _differences(renamed, want, tol) == ["a.norms: keys ['x', 'y'] differ"]
    assert _differences({**want, "ids": ["x", "y"]}, want, tol) == ["ids: 2 items, golden 1"]
    assert _differences({**want, "ids": [1]}, {**want, "ids": [1.0]}, tol) == [
        "ids[0]: 1, golden 1.0"]
