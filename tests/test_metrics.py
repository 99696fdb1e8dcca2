"""mIoU / mPrecision / mRecall / mF1 in the paper's and the dataset-level definitions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fedrc_edge.maths.labels import CITYSCAPES_LABELID_TO_TRAINID, SPACES
from fedrc_edge.maths.metrics import SegmentationMetrics, confusion


def _two_images() -> SegmentationMetrics:
    m = SegmentationMetrics(3)
    m.add(np.array([[0, 1], [1, 1]]), np.array([[0, 0], [1, 1]], np.uint8))
    m.add(np.array([[1, 1], [0, 0]]), np.array([[1, 1], [1, 255]], np.uint8))
    return m


def test_paper_definition_hand_computed() -> None:
    p = _two_images().paper()
    iou, pre, rec, f1 = (p["per_class"][k] for k in ("IoU", "Precision", "Recall", "F1"))
    assert iou[:2] == pytest.approx([25.0, 200 / 3])
    assert pre[:2] == pytest.approx([50.0, 250 / 3])
    assert rec[:2] == pytest.approx([50.0, 250 / 3])  # class 0's empty 2nd term is skipped
    assert f1[:2] == pytest.approx([50.0, 250 / 3])
    assert iou[2] is None and f1[2] is None  # class 2 never appears: no term at all
    assert p["mIoU"] == pytest.approx((25 + 200 / 3) / 2)
    assert p["mF1"] == pytest.approx((50 + 250 / 3) / 2)


def test_dataset_definition_hand_computed() -> None:
    d = _two_images().dataset()
    assert d["per_class"]["IoU"][:2] == pytest.approx([100 / 3, 200 / 3])
    assert d["per_class"]["Precision"][:2] == pytest.approx([50.0, 80.0])
    assert d["per_class"]["Recall"][:2] == pytest.approx([50.0, 80.0])
    assert d["per_class"]["F1"][:2] == pytest.approx([50.0, 80.0])
    assert d["mIoU"] == pytest.approx(50.0)


def test_confusion_ignores_255() -> None:
    cm = confusion(np.array([0, 1, 1]), np.array([0, 255, 1], np.uint8), 2)
    assert cm.tolist() == [[1, 0], [0, 1]]


def test_agrees_with_cityscapesscripts(tmp_path: Path) -> None:
    from cityscapesscripts.evaluation import evalPixelLevelSemanticLabeling as csev
    from cityscapesscripts.helpers.labels import labels

    eval_ids = [lab.id for lab in labels if not lab.ignoreInEval and lab.id >= 0]
    rng = np.random.default_rng(0)
    preds, gts = [], []
    ours = SegmentationMetrics(19)
    lut = np.array(CITYSCAPES_LABELID_TO_TRAINID + (255,) * (256 - 34), dtype=np.uint8)
    for i in range(4):
        gt = rng.integers(0, 34, (32, 64), dtype=np.uint8)
        right = rng.random(gt.shape) < 0.6
        pred = np.where(right & np.isin(gt, eval_ids), gt,
                        rng.choice(eval_ids, gt.shape)).astype(np.uint8)
        stem = f"aachen_000000_00000{i}"
        gp = tmp_path / f"{stem}_gtFine_labelIds.png"
        pp = tmp_path / f"{stem}_pred.png"
        cv2.imwrite(str(gp), gt)
        cv2.imwrite(str(pp), pred)
        gts.append(str(gp))
        preds.append(str(pp))
        ours.add(lut[pred].astype(np.int64), SPACES["cityscapes-labelid"].lut[gt])
    args = csev.args
    args.evalInstLevelScore = False
    args.JSONOutput = False
    args.quiet = True
    args.exportFile = str(tmp_path / "result.json")
    args.evalPixelAccuracy = False
    res = csev.evaluateImgLists(preds, gts, args)
    theirs = res["classScores"]
    mine = ours.dataset()["per_class"]["IoU"]
    names = SPACES["cityscapes-labelid"].classes
    for k, name in enumerate(names):
        assert mine[k] == pytest.approx(theirs[name] * 100, abs=1e-9), name
    assert ours.dataset()["mIoU"] == pytest.approx(res["averageScoreClasses"] * 100, abs=1e-9)


def test_evaluate_confusion_rows_are_the_truths_pixels(tmp_path: Path, example_logs: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    """Each row of the confusion matrix sums to the ground-truth pixels of its class, counted
    here from the test masks decoded by mcap-ros2-support; --confusion draws it as a PNG."""
    import json

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from fedrc_edge.cli import main

    counts = np.zeros(11, dtype=np.int64)
    for log in sorted((example_logs / "test").glob("*/*.mcap")):
        with open(log, "rb") as fh:
            for _, _ch, _m, ros in make_reader(fh, decoder_factories=[DecoderFactory()]
                                              ).iter_decoded_messages(topics=["/camera/labels"]):
                mask = np.frombuffer(bytes(ros.data), np.uint8)
                counts += np.bincount(mask[mask < 11], minlength=11)
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    png = tmp_path / "cm.png"
    capsys.readouterr()
    assert main(["evaluate", str(g0), str(example_logs / "test"), "--device", "cpu",
                 "--confusion", str(png), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert np.asarray(doc["confusion"]).sum(axis=1).tolist() == counts.tolist()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["evaluate", str(g0), str(example_logs / "test"), "--confusion", str(png)]) == 3


def _never_predicted() -> SegmentationMetrics:
    """Class 2 is in the ground truth (3 pixels) and never predicted."""
    m = SegmentationMetrics(3)
    m.add(np.array([[0, 1], [1, 1]]), np.array([[0, 0], [1, 2]], np.uint8))
    m.add(np.array([[0, 1], [0, 1]]), np.array([[2, 2], [0, 1]], np.uint8))
    return m


def test_a_never_predicted_class_counts_precision_zero_in_both_definitions() -> None:
    """By hand: dataset TP [2, 2, 0], FP [1, 3, 0], FN [1, 0, 3]; per image, class 2's
    precision is 0/0 in both images, its recall 0 in both."""
    d = _never_predicted().dataset()
    assert d["per_class"]["Precision"] == pytest.approx([200 / 3, 40.0, 0.0])
    assert d["mPrecision"] == pytest.approx((200 / 3 + 40) / 3)
    assert d["mPrecision_literal"] == pytest.approx((200 / 3 + 40) / 2)
    assert d["mF1"] == pytest.approx((200 / 3 + 400 / 7 + 0) / 3)
    assert d["mF1_literal"] == d["mF1"]  # 2TP/(2TP+FP+FN) is defined (0) already
    p = _never_predicted().paper()
    assert p["per_class"]["Precision"] == pytest.approx([75.0, 500 / 12, 0.0])
    assert p["per_class"]["F1"] == pytest.approx([75.0, 1000 / 17, 0.0])
    assert p["mF1"] == pytest.approx((75 + 1000 / 17) / 3)
    assert p["mF1_literal"] == pytest.approx((75 + 1000 / 17) / 2)  # class 2 left out
    assert p["mPrecision_literal"] == pytest.approx((75 + 500 / 12) / 2)
    assert p["covers"] == {"mIoU": 3, "mPrecision": 3, "mRecall": 3, "mF1": 3,
                           "mPrecision_literal": 2, "mF1_literal": 2}
