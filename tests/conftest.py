from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("FEDRC_CACHE_DIR", "/tmp/fedrc-test-cache-unused")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
CAMVID = SHARED / "datasets" / "camvid"


# The fast tier (`pytest -m "not slow"`, the development loop) and the rule for what is
# slow: a test module is marked slow when its tests start a real server (moto's S3 server,
# a Ray cluster, Debian's chromium), run the federation's runners or the CLI as OS
# processes (the SIGKILL trials among them), fuzz, install packages, replay the golden
# scenarios or the README, or build headers of 250,000 vehicles: whatever takes the
# module past about ten seconds here. Every module of the library keeps unit tests in
# the fast tier; CI runs both tiers (the README's full command).
SLOW_MODULES = frozenset({
    "test_federation", "test_federation_kill", "test_federation_page",
    "test_federation_unwedged", "test_hostile_federation", "test_kill", "test_ray",
    "test_object_store", "test_location_matrix", "test_s3_whole_objects", "test_fuzz",
    "test_large_headers", "test_flower", "test_readme", "test_cli_scenarios",
    "test_packaging", "test_interrupts", "test_export", "test_compositions",
    "test_simulate", "test_strategies_end_to_end", "test_validation", "test_fast_start",
    "test_state_confinement", "test_hostile_checkpoints", "test_hostile_logs",
    "test_store_faults", "test_soak", "test_full_disks",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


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


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Ed25519 keys of a federation's cloud and its three edges A, B and C, and their
    roster (roster.toml: each id's key file)."""
    from fedrc_edge.cli import main

    folder = tmp_path_factory.mktemp("keys")
    for who in ("cloud", "A", "B", "C"):
        assert main(["keys", "new", "--out", str(folder / who)]) == 0
    (folder / "roster.toml").write_text("".join(f'{w} = "{w}.pub"\n'
                                                for w in ("cloud", "A", "B", "C")))
    return folder
