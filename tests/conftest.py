from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("FEDRC_CACHE_DIR", "/tmp/fedrc-test-cache-unused")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
CAMVID = SHARED / "datasets" / "camvid"


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FEDRC_CACHE_DIR", str(tmp_path / "stats-cache"))


@pytest.fixture
def camvid() -> Path:
    if not (CAMVID / "train").is_dir():
        pytest.skip("../shared/datasets/camvid is absent (real CamVid needed for this test)")
    return CAMVID


@pytest.fixture(scope="session")
def example_logs() -> Path:
    from fedrc_edge.experiments.demo import example_logs as logs

    return logs()


@pytest.fixture
def g0(tmp_path: Path) -> Path:
    """A round-0 global of the tiny model at 32x32 (FedRC), in the test's folder."""
    from fedrc_edge.cli import main

    p = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(p)]) == 0
    return p
