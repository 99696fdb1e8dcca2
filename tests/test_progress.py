"""Progress that reads anywhere: plain lines off a terminal, at most one per 10 s, with the
count, the total and an ETA; totals that are the steps training really takes; --quiet,
--verbose, FEDRC_LOG and --log-file."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fedrc_edge.cli import main
from fedrc_edge.edge.frames import Sample
from fedrc_edge.edge.training import TrainConfig, batches, planned_steps
from fedrc_edge.runtime import progress as progress_module
from fedrc_edge.runtime.progress import LineProgress, configure_logging


class _Frames:
    def __init__(self, n: int) -> None:
        self.n = n

    def epoch(self, rng: np.random.Generator) -> Iterator[Sample]:
        for _ in range(self.n):
            yield Sample(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8))


@given(st.integers(1, 40), st.integers(1, 9), st.integers(1, 3))
def test_planned_steps_are_the_batches_training_takes(n: int, batch: int, epochs: int) -> None:
    cfg = TrainConfig((2, 2), batch, 1e-3, (0.9, 0.999), 0.0, epochs, None)
    taken = sum(1 for _ in batches(_Frames(n), cfg, np.random.default_rng(0)))  # type: ignore[arg-type]
    assert planned_steps(n, cfg) == taken
    steps = TrainConfig((2, 2), batch, 1e-3, (0.9, 0.999), 0.0, None, epochs * 3)
    assert planned_steps(n, steps) == epochs * 3


def test_lines_are_rate_limited_and_say_where_they_are(monkeypatch: pytest.MonkeyPatch,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    clock = [1000.0]
    monkeypatch.setattr(progress_module.time, "monotonic", lambda: clock[0])
    configure_logging()
    progress_module.LOG.propagate = True  # let caplog see the records
    with caplog.at_level(logging.INFO, logger="fedrc"):
        p = LineProgress("fedrc ingest a")
        p.phase("training", 40, "steps")
        for _ in range(10):  # 3 s a step: a line every fourth step (10 s)
            clock[0] += 3.0
            p.advance(1, "vehicle v1")
        p.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "fedrc ingest a: training 4/40 steps (10%), 12s elapsed, ETA 1m48s (vehicle v1)",
        "fedrc ingest a: training 8/40 steps (20%), 24s elapsed, ETA 1m36s (vehicle v1)",
        "fedrc ingest a: training 10/40 steps (25%), 30s elapsed, ETA 1m30s (vehicle v1)",
    ]


def test_quiet_verbose_and_log_files(tmp_path: Path, example_logs: Path,
                                     capsys: pytest.CaptureFixture[str],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    ingest = ["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
              "--local-steps", "2"]
    capsys.readouterr()
    monkeypatch.setattr(progress_module, "LINE_EVERY_S", 1e9)  # never due: no line at all
    assert main([*ingest, "--out", str(tmp_path / "e0.fedrc")]) == 0
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(progress_module, "LINE_EVERY_S", 0.0)  # a line every step
    assert main([*ingest, "--out", str(tmp_path / "e1.fedrc")]) == 0
    err = capsys.readouterr().err  # stderr is no terminal here: plain lines
    assert "fedrc ingest a: training 4/4 steps (100%)" in err
    log = tmp_path / "run.log"
    assert main(["--quiet", "--log-file", str(log), *ingest, "--out",
                 str(tmp_path / "e2.fedrc")]) == 0
    assert capsys.readouterr().err == ""
    assert "INFO fedrc ingest a: training 4/4 steps (100%)" in log.read_text()
    monkeypatch.setenv("FEDRC_LOG", "WARNING")
    assert main([*ingest, "--out", str(tmp_path / "e3.fedrc")]) == 0
    assert capsys.readouterr().err == ""
    assert main(["-q", "-v", "models"]) == 2
