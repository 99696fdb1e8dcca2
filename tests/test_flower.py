"""FedRC for Flower users (tests/flower_cases.py). Flower 1.42 pins typer 0.20, rich 14 and
protobuf 6, older than this tool's own environment takes (under typer 0.20 its --help
prints "\\[default: ...]"); so the test environment has flwr without its dependencies, as an
oracle of Flower's strategy code, and `scripts/setup.sh --test` makes `.venv-flower`, with
the flower extra and its real dependencies, where these cases run. Where Flower's
simulation imports here, they run here."""

from __future__ import annotations

import importlib.util
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOWER_PYTHON = ROOT / ".venv-flower" / "bin" / "python"
CASES = Path(__file__).with_name("flower_cases.py")


def _flower_here() -> bool:
    try:
        return importlib.util.find_spec("flwr.simulation") is not None and \
            importlib.util.find_spec("tomli") is not None
    except ImportError:
        return False


if _flower_here():
    from .flower_cases import *  # noqa: F403
else:
    def test_the_flower_extra_in_its_own_environment() -> None:
        if not FLOWER_PYTHON.is_file():
            pytest.skip(".venv-flower is absent (scripts/setup.sh --test makes it)")
        res = subprocess.run([str(FLOWER_PYTHON), "-m", "pytest", "-q", "-p",
                              "no:cacheprovider", str(CASES)], cwd=ROOT, capture_output=True,
                             text=True, timeout=900)
        assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
        assert "4 passed" in res.stdout, res.stdout[-2000:]
