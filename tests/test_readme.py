"""The README's examples run as written: the federation by hand on the bundled logs, and
the "Use it from Python" block."""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
from pathlib import Path

import pytest

from fedrc_edge.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str) -> str:
    start = README.index(title)
    nxt = README.find("\n#", start + len(title))
    return README[start: nxt if nxt > 0 else len(README)]


def test_the_federation_by_hand_runs_as_written(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    block = _section("A federation by hand, as written")
    lines = [ln.strip() for ln in block.splitlines() if ln.startswith("    fedrc ")]
    assert len(lines) == 7
    monkeypatch.chdir(tmp_path)
    logs = str(ROOT / "fedrc_edge" / "data" / "example_logs")
    for line in lines:
        argv = shlex.split(line.split("#")[0].replace("$logs", logs))[1:]
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(argv) == 0, line
    for name in ("g1.fedrc", "confusion.png", "predictions.mcap", "model.onnx"):
        assert (tmp_path / name).is_file(), name


def test_the_python_example_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = re.search(r"### Use it from Python\n\n```python\n(.*?)```", README, re.S)
    assert code is not None
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        exec(compile(code.group(1), "README.md", "exec"), {})
    finally:
        os.chdir(cwd)
    assert re.search(r"mIoU \d+\.\d%", capsys.readouterr().out)
    assert (tmp_path / "g1.fedrc").is_file()


def test_every_api_name_is_documented() -> None:
    import fedrc_edge

    for name in fedrc_edge.__all__[1:]:
        doc = getattr(fedrc_edge, name).__doc__ or ""
        assert doc.strip() and not doc.startswith(name + "("), name  # not a dataclass repr
