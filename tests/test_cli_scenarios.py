"""Replays the golden command scenarios in cli/scenarios against the real CLI.

Set FEDRC_UPDATE_GOLDEN=1 to rewrite cli/golden/ after a deliberate change.
"""

from __future__ import annotations

import io
import json
import os
import re
from contextlib import redirect_stderr, redirect_stdout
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
            assert got == expected, f"{where}: output differs from {path}"
