"""The README's examples run as written: the federation by hand on the bundled logs, and
the "Use it from Python" block."""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import read_header

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str) -> str:
    start = README.index(title)
    nxt = README.find("\n#", start + len(title))
    return README[start: nxt if nxt > 0 else len(README)]


def _commands(block: str) -> list[str]:
    """The shell lines of a README block as printed: indented code, continuations joined."""
    out: list[str] = []
    for ln in block.splitlines():
        if not ln.startswith("    ") or ln.strip().startswith("#"):
            continue
        if out and out[-1].endswith("\\"):
            out[-1] = out[-1][:-1] + " " + ln.strip()
        else:
            out.append(ln.strip())
    return out


def _run_block(lines: list[str], cwd: Path, logs: str) -> None:
    """Each line as a user types it in ``cwd``: `fedrc` lines through the CLI in-process,
    shell lines (`printf ... > file`) through bash; `source`, `cd`, `mkdir` and `logs=`
    set up the folder the test already stands in, and `pip install` is the test set-up's."""
    for line in lines:
        cmd = line.split("  #")[0].strip()
        if cmd.startswith(("source ", "mkdir ", "logs=", "cd ")) or "pip install" in cmd:
            continue
        if cmd.startswith("fedrc "):
            argv = shlex.split(cmd.replace("$logs", logs))[1:]
            with contextlib.redirect_stdout(io.StringIO()):
                assert main(argv) == 0, line
        elif cmd.startswith("../.venv-flower/bin/python "):  # the repository's, as made
            argv = [a.replace("../", f"{ROOT}/", 1) if a.startswith("../") else a
                    for a in shlex.split(cmd)]
            subprocess.run(argv, cwd=cwd, check=True)
        else:
            subprocess.run(["bash", "-c", cmd], cwd=cwd, check=True)


def test_the_readme_blocks_run_as_written(tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The federation by hand, then the signed flow and the Ray block in the same scratch
    folder, each line as printed."""
    try_dir = tmp_path / "try"
    try_dir.mkdir()
    monkeypatch.chdir(try_dir)
    logs = str(ROOT / "fedrc_edge" / "data" / "example_logs")
    by_hand = _commands(_section("A federation by hand, as written"))
    assert sum(c.startswith("fedrc ") for c in by_hand) == 7
    assert "mkdir -p try && cd try" in by_hand[1] and by_hand[2].startswith("logs=../")
    _run_block(by_hand, try_dir, logs)
    for name in ("g1.fedrc", "confusion.png", "predictions.mcap", "model.onnx"):
        assert (try_dir / name).is_file(), name
    signed = _commands(_section("### Between untrusted machines"))
    _run_block(signed, try_dir, logs)
    assert (try_dir / "g1-signed.fedrc").is_file() and (try_dir / "roster.toml").is_file()
    assert (try_dir / "g1-clipped.fedrc").is_file()
    federation = _commands(_section("## Run a federation").split("As a systemd service")[0])
    assert [c.split()[1] for c in federation] == ["cloud", "edge", "cloud", "status"]
    _run_block(federation, try_dir, logs)
    assert len(list((try_dir / "fed" / "rounds" / "000001").glob("global.*.fedrc"))) == 1
    watch = _commands(_section("## Watch a federation"))
    assert [c.split()[1] for c in watch] == ["status", "cloud"]
    _run_block(watch, try_dir, logs)
    assert "data-status=\"merged\"" in (try_dir / "status-page" / "index.html").read_text()
    assert (try_dir / "fed" / "status" / "index.html").is_file()
    assert "fedrc_round{" in (try_dir / "fedrc-cloud.prom").read_text()
    ray_block = _commands(_section("## An edge on a Ray cluster and an object store")
                          .split("Every argument that names logs")[0])
    assert any("pip install '.[ray]'" in c for c in ray_block)
    pytest.importorskip("ray", reason="Ray is in the test extras")
    _run_block(ray_block, try_dir, logs)
    assert (try_dir / "city-a-ray.fedrc").is_file()
    flower = _commands(_section("## From Flower"))
    assert [c.split()[0] for c in flower] == ["python3", "../.venv-flower/bin/python",
                                              "fedrc", "fedrc"]
    if not (ROOT / ".venv-flower" / "bin" / "python").is_file():
        pytest.skip(".venv-flower is absent (scripts/setup.sh --test makes it)")
    _run_block(flower[1:], try_dir, logs)  # the environment is the test set-up's
    assert {c.id for c in read_header(try_dir / "g1-flower.fedrc").children} == {
        "city-a", "city-b", "city-f"}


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
