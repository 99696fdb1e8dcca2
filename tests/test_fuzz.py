"""Mutated logs and checkpoints never make the tool fail (exit 1), hang or exhaust memory:
every input ends in exit 0 or one `error:` line with exit 3 (tests/fuzzing.py). A longer
campaign: `python benchmarks/fuzz.py`."""

from __future__ import annotations

import os
import random
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from .fuzzing import Campaign, Corpus, Worker, build_corpus, run_one, run_schema_text

EXAMPLES = int(os.environ.get("FEDRC_FUZZ_EXAMPLES", "250"))


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Corpus:
    return build_corpus(tmp_path_factory.mktemp("fuzz"))


@pytest.fixture(scope="module")
def worker() -> Iterator[Worker]:
    w = Worker(timeout=60)
    yield w
    w.close()


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(rng=st.randoms(use_true_random=False))
def test_mutated_inputs_exit_0_or_3(rng: random.Random, corpus: Corpus, worker: Worker,
                                    ) -> None:
    campaign = Campaign()
    run_one(worker, corpus, campaign, rng)
    assert campaign.failures == [], campaign.failures
    assert campaign.peak_rss_kb < 3 << 20  # KiB: the worker runs under a 4 GiB limit


@settings(max_examples=max(EXAMPLES // 5, 10), deadline=None, derandomize=True,
          database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(rng=st.randoms(use_true_random=False))
def test_mutated_schema_text_is_damage(rng: random.Random, corpus: Corpus, worker: Worker
                                       ) -> None:
    """Mutated ROS 2 message definitions and protobuf descriptors on valid messages."""
    campaign = Campaign()
    run_schema_text(worker, corpus, campaign, rng)
    assert campaign.failures == [], campaign.failures


def test_worker_reports_what_a_bug_would_look_like(corpus: Corpus, worker: Worker,
                                                   tmp_path: Path) -> None:
    """The harness can fail: an unknown command is a usage error (2), not 0 or 3."""
    campaign = Campaign()
    campaign.add(["no-such-command"], worker.run(["no-such-command"]), "probe")
    assert campaign.codes == {"2": 1} and len(campaign.failures) == 1
