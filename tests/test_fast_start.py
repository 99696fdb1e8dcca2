"""Commands that need no model start without importing torch (`fedrc --version` and
`fedrc inspect` in well under a second; benchmarks/bench_start.py measures it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fedrc_edge.cli import main

PROBE = """
import contextlib, io, json, sys
from fedrc_edge.cli import main
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    try:
        code = main(json.loads(sys.argv[1]))
    except SystemExit as exc:
        code = exc.code
heavy = ("numpy", "torch", "s3fs", "botocore", "aiobotocore", "aiohttp", "gcsfs", "adlfs")
print(json.dumps({"code": code, "torch": "torch" in sys.modules,
                  "heavy": sorted({m.split(".")[0] for m in sys.modules} & set(heavy))}))
"""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("start") / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(p)]) == 0
    return p


def test_no_torch_for_commands_that_need_no_model(checkpoint: Path, example_logs: Path,
                                                  tmp_path: Path) -> None:
    import json

    log = next(example_logs.glob("city-a/*/*.mcap"))
    commands = [["--version"], ["--help"], ["-h"], ["inspect", str(checkpoint)],
                ["inspect", str(log)], ["stats", str(example_logs / "city-a"), "--no-cache"],
                ["models"], ["strategies"], ["keys", "new", "--out", str(tmp_path / "k")],
                ["keys", "show", str(tmp_path / "k.pub")]]
    for argv in commands:
        res = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argv)], check=True,
                             capture_output=True, text=True)
        doc = json.loads(res.stdout)
        assert (doc["code"], doc["torch"]) == (0, False), (argv, doc)


def test_python_dash_m_runs_the_cli() -> None:
    for module in ("fedrc_edge", "fedrc_edge.cli"):
        res = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True,
                             text=True, check=True)
        assert res.stdout.startswith("fedrc ")



def _every_help() -> list[list[str]]:
    """`--version`, `--help` and every command's and group's `--help`, from the
    application itself (a command added later is covered)."""
    from fedrc_edge.cli import COMMANDS, GROUPS

    out = [["--version"], ["--help"]]
    out += [[name, "--help"] for name, _ in COMMANDS]
    for group, app in GROUPS:
        out.append([group, "--help"])
        out += [[group, c.name or "", "--help"] for c in app.registered_commands]
    return out


def test_version_and_every_help_import_no_numeric_stack_nor_store_client() -> None:
    """Issue 49: before, `fedrc --version` imported numpy (cli.cloud -> maths.weights ->
    maths.stats) and every help did too. Checked in a fresh interpreter, by sys.modules."""
    import json

    helps = _every_help()
    assert len(helps) > 25
    for argv in helps:
        res = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argv)],
                             check=True, capture_output=True, text=True)
        doc = json.loads(res.stdout)
        assert (doc["code"], doc["heavy"]) == (0, []), (argv, doc)


def test_version_is_answered_before_the_application_is_built() -> None:
    """`fedrc --version` is printed by the entry point itself: neither typer nor any command
    module, nor a key library, is imported (the rest of its start-up is the interpreter's)."""
    probe = ("import sys\nfrom fedrc_edge.cli import run\nsys.argv = ['fedrc', '--version']\n"
             "try:\n    run()\nexcept SystemExit as exc:\n    code = exc.code\n"
             "mods = sorted(m for m in sys.modules if m.split('.')[0] in "
             "('typer', 'click', 'pydantic', 'cryptography', 'numpy') "
             "or m.startswith('fedrc_edge.cli.'))\n"
             "print(code, mods, file=sys.stderr)")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True)
    assert res.stdout.startswith("fedrc ")
    assert res.stderr.strip() == "0 []", res.stderr


def test_inspect_of_a_checkpoint_loads_no_key_library(checkpoint: Path) -> None:
    """An unsigned checkpoint's `inspect` has no signature to check: cryptography, whose
    import costs about a tenth of the command's start, is not imported."""
    import json

    probe = PROBE.replace('heavy = ("numpy",', 'heavy = ("cryptography", "numpy",')
    res = subprocess.run([sys.executable, "-c", probe, json.dumps(["inspect", str(checkpoint)])],
                         check=True, capture_output=True, text=True)
    assert json.loads(res.stdout)["heavy"] == []
