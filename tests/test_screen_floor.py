"""The update screen's floor holds at the honest scale (issue 47, item 2).

A reversed update at 10.1x an honest edge's, beside that one honest edge, is refused at the
default ratio (with the old floor, 1% of |base|, it passed: the floor lifted the yardstick
above the honest update). Honest CamVid rounds are replayed from the norms their globals
recorded (tests/data/camvid-screen-norms.csv, written by experiments/update_norms.py from
the table's runs; reviewed, not regenerated): no honest edge is refused by the default
screen, and the floor never lifts a round's yardstick.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import safetensors
import safetensors.torch

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import write_checkpoint
from fedrc_edge.maths.update_floor import DEFAULT_MIN_UPDATE_SCALE

from .helpers import two_edges

NORMS = Path(__file__).parent / "data" / "camvid-screen-norms.csv"
RATIO = 10.0  # --max-update-ratio's default


@pytest.fixture(scope="module")
def honest(tmp_path_factory: pytest.TempPathFactory, example_logs: Path) -> dict[str, Path]:
    """g0 and two honest edges after one local step each (the held-out attack suite's
    training: the smallest honest update there is)."""
    return two_edges(tmp_path_factory.mktemp("floor"), example_logs, "--local-steps", "1")


def reversed_update(honest: dict[str, Path], factor: float) -> Path:
    """Edge b's header (its honest claims) with parameters base - factor x (a - base):
    a's update reversed and scaled; b's own BatchNorm buffers."""
    base = safetensors.torch.load_file(str(honest["g0"]))
    a = safetensors.torch.load_file(str(honest["a"]))
    b = safetensors.torch.load_file(str(honest["b"]))
    with safetensors.safe_open(str(honest["b"]), "pt") as f:
        head = json.loads(f.metadata()["fedrc"])
    tensors = {}
    for k, v in b.items():
        floating_param = v.is_floating_point() and not k.rsplit(".", 1)[-1].startswith(
            ("running_", "num_batches"))
        tensors[k] = base[k] - factor * (a[k] - base[k]) if floating_param else v
    out = honest["dir"] / f"liar-{factor}.fedrc"
    write_checkpoint(out, head, tensors, force=True)
    return out


def test_a_reversed_update_at_10_1x_beside_one_honest_edge_is_refused(
        honest: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    liar = reversed_update(honest, 10.1)
    capsys.readouterr()
    code = main(["merge", str(honest["a"]), str(liar), "--base", str(honest["g0"]),
                 "--out", str(tmp_path / "g1.fedrc")])
    err = capsys.readouterr().err
    assert code == 3, err
    assert f"error: {liar}: update: norm " in err and "is 10.1x the lower median" in err, err
    # the old floor (1% of |base|, 0.6187 here) lifted the yardstick above the honest
    # update (0.2446): the same liar passed
    assert main(["merge", str(honest["a"]), str(liar), "--base", str(honest["g0"]),
                 "--min-update-scale", "0.01", "--out", str(tmp_path / "old.fedrc")]) == 0


def test_a_reversed_update_at_9_9x_is_the_screens_limit_not_a_refusal(
        honest: dict[str, Path], tmp_path: Path) -> None:
    """The screen's limit is the ratio: under it, the update is merged (what bounds a liar
    under the ratio is --robust; formats/strategies.md)."""
    liar = reversed_update(honest, 9.9)
    assert main(["merge", str(honest["a"]), str(liar), "--base", str(honest["g0"]),
                 "--out", str(tmp_path / "g1.fedrc")]) == 0


def _rows() -> list[dict[str, str]]:
    with open(NORMS, newline="") as f:
        return list(csv.DictReader(f))


def test_the_replayed_rounds_cover_the_table() -> None:
    rows = _rows()
    runs = {r["run"] for r in rows}
    assert len(runs) >= 44, sorted(runs)  # every run of the table: 5 or 3 seeds an entry
    for run in runs:
        assert {int(r["round"]) for r in rows if r["run"] == run} == set(range(1, 41)), run
    assert {r["group"] for r in rows} == {"parameters", "running_mean", "running_var"}
    assert {int(r["edges"]) for r in rows} == {4}


def test_no_honest_camvid_round_is_refused_and_the_floor_never_lifts_the_yardstick() -> None:
    """Replayed by hand from formats/checkpoint.md §8: yardstick = max(lower median,
    floor x |base|); an edge is refused when its norm exceeds RATIO x the yardstick."""
    worst = 0.0
    for r in _rows():
        floor = DEFAULT_MIN_UPDATE_SCALE * float(r["base_norm"])
        low = float(r["lower_median"])
        assert floor < low, r  # the floor is under every honest round's scale
        ratio = float(r["largest_update"]) / max(low, floor)
        assert ratio <= RATIO, r
        worst = max(worst, ratio)
    assert worst > 1.0  # the replay measures something
