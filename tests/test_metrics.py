"""plan_metrics: hand-computed cases per convention, brute-force cross-checks, Random row."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geoworld_cli.errors import ConfigError
from geoworld_cli.evaluation.metrics import plan_metrics, sequence_iou

# Three episodes, T = 3.
PRED = [[1, 2, 3], [4, 4, 5], [7, 8, 10]]
GT = [[1, 2, 3], [4, 5, 6], [9, 8, 7]]


def test_default_conventions_hand_computed():
    m = plan_metrics(PRED, GT)
    assert m["sr"] == pytest.approx(100 / 3)  # only episode 0 is fully right
    assert m["macc"] == pytest.approx(100 * 5 / 9)  # 3 + 1 + 1 correct steps
    # Set IoUs: {1,2,3} vs {1,2,3} = 1; {4,5} vs {4,5,6} = 2/3; {7,8,10} vs {7,8,9} = 2/4.
    assert m["miou"] == pytest.approx(100 * (1 + 2 / 3 + 1 / 2) / 3)


def test_batch_iou_pdpp_miou1_hand_computed():
    # One batch of all 3: pred set {1,2,3,4,5,7,8,10}, gt set {1..9}: 7 / 10.
    assert plan_metrics(PRED, GT, miou="batch", batch_size=3)["miou"] == pytest.approx(70.0)
    assert plan_metrics(PRED, GT, miou="batch", batch_size=8)["miou"] == pytest.approx(70.0)
    # Batches [0, 1] and [2]: {1..5} vs {1..6} = 5/6 (weight 2), then 2/4 (weight 1).
    ref = (2 * 100 * 5 / 6 + 1 * 50.0) / 3
    assert plan_metrics(PRED, GT, miou="batch", batch_size=2)["miou"] == pytest.approx(ref)
    # Batches of one episode are the per-sequence IoU.
    one = plan_metrics(PRED, GT, miou="batch", batch_size=1)["miou"]
    assert one == pytest.approx(plan_metrics(PRED, GT)["miou"])


def test_cumulative_iou_schema_viterbiplannet_hand_computed():
    # Never cleared: 3/3, then {1..5} vs {1..6} = 5/6, then {1,..,5,7,8,10} vs {1..9} = 7/10.
    ref = 100 * (1 + 5 / 6 + 7 / 10) / 3
    assert plan_metrics(PRED, GT, miou="cumulative")["miou"] == pytest.approx(ref)
    # Restarted per batch of 2: 1, 5/6 | 2/4.
    ref2 = 100 * (1 + 5 / 6 + 1 / 2) / 3
    assert plan_metrics(PRED, GT, miou="cumulative", batch_size=2)["miou"] == pytest.approx(ref2)


def test_bitwise_iou_p3iv_hand_computed():
    # ids + 1: ep1 p=[5,5,6], g=[5,6,7]: AND 5+4+6=15, OR 5+7+7=19; ep2 p=[8,9,11], g=[10,9,8]:
    # AND 8+9+8=25, OR 10+9+11=30; ep0 identical -> 1.
    ref = 100 * (1 + 15 / 19 + 25 / 30) / 3
    assert plan_metrics(PRED, GT, miou="bitwise")["miou"] == pytest.approx(ref, abs=1e-5)
    # Raw ids (SCHEMA's Viterbi line): ep1 AND 4+4+4=12, OR 4+5+7=16; ep2 AND 1+8+2=11, OR 15+8+15.
    ref0 = 100 * (1 + 12 / 16 + 11 / 38) / 3
    got0 = plan_metrics(PRED, GT, miou="bitwise", bitwise_offset=0)["miou"]
    assert got0 == pytest.approx(ref0, abs=1e-5)


def test_macro_precision_p3iv_hand_computed():
    # Labels 1..10 (union of gt and pred). Precision per class: 1, 2, 3, 8 -> 1; 4 -> 1/2
    # (predicted twice, right once); 5, 7, 10 -> 0 (wrong); 6, 9 -> 0 (never predicted).
    m = plan_metrics(PRED, GT, macc="macro_precision")
    assert m["macc"] == pytest.approx(100 * 4.5 / 10)
    assert m["sr"] == pytest.approx(100 / 3)


def brute_set_iou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    out = []
    for p, g in zip(pred.tolist(), gt.tolist(), strict=True):
        a, b = set(p), set(g)
        out.append(100.0 * len(a & b) / len(a | b))
    return np.array(out)


def test_vectorised_sequence_iou_matches_python_sets():
    rng = np.random.default_rng(0)
    for T in (1, 3, 6):
        pred = rng.integers(0, 5, (300, T))  # few classes: many repeats within an episode
        gt = rng.integers(0, 5, (300, T))
        np.testing.assert_allclose(sequence_iou(pred, gt), brute_set_iou(pred, gt), rtol=1e-12)


def test_tensor_inputs_and_perfect_plans():
    gt = torch.randint(0, 50, (40, 4), generator=torch.Generator().manual_seed(1))
    for mode, kw in [
        ("sequence", {}),
        ("batch", {"batch_size": 7}),
        ("cumulative", {}),
        ("bitwise", {}),
    ]:
        m = plan_metrics(gt.clone(), gt, miou=mode, **kw)
        assert m["sr"] == 100.0 and m["macc"] == 100.0
        assert m["miou"] == pytest.approx(100.0)
    assert plan_metrics(gt, gt, macc="macro_precision")["macc"] == pytest.approx(100.0)


def test_uniform_random_predictor_matches_the_published_random_row():
    # CrossTask Random (DDN Table 1): mAcc 0.94, mIoU 1.66 at T = 3 over 105 classes.
    rng = np.random.default_rng(2024)
    gt = rng.integers(0, 105, (50_000, 3))
    pred = rng.integers(0, 105, (50_000, 3))
    m = plan_metrics(pred, gt)
    assert m["macc"] == pytest.approx(100 / 105, abs=0.1)  # binomial std is 0.025
    assert 1.3 < m["miou"] < 1.9
    assert m["sr"] < 0.01
    mp = plan_metrics(pred, gt, macc="macro_precision")["macc"]
    assert mp == pytest.approx(100 / 105, abs=0.1)


@pytest.mark.parametrize(
    "pred,gt,kw,match",
    [
        (np.zeros((3, 2), int), np.zeros((3, 3), int), {}, r"expected the shape of gt \(3, 3\)"),
        (
            np.zeros((3, 3)),
            np.zeros((3, 3), int),
            {},
            "pred: expected integer step ids, got dtype float64",
        ),
        (np.zeros(3, int), np.zeros(3, int), {}, r"expected shape \(episodes, T\)"),
        (np.zeros((0, 3), int), np.zeros((0, 3), int), {}, "both >= 1"),
        (np.zeros((2, 3), bool), np.zeros((2, 3), int), {}, "dtype bool"),
        (-np.ones((2, 3), int), np.zeros((2, 3), int), {}, "ids must be >= 0"),
        (np.zeros((2, 3), int), np.zeros((2, 3), int), {"miou": "iou"}, "miou: expected one of"),
        (np.zeros((2, 3), int), np.zeros((2, 3), int), {"macc": "macro"}, "macc: expected one of"),
        (np.zeros((2, 3), int), np.zeros((2, 3), int), {"miou": "batch"}, "needs a batch size"),
        (np.zeros((2, 3), int), np.zeros((2, 3), int), {"batch_size": 0}, "batch_size"),
        (np.zeros((2, 3), int), np.zeros((2, 3), int), {"batch_size": 2.5}, "batch_size"),
        ([[1, 2], [3]], [[1, 2], [3, 4]], {}, "pred: expected a rectangular"),
    ],
)
def test_bad_inputs_are_config_errors(pred, gt, kw, match):
    with pytest.raises(ConfigError, match=match):
        plan_metrics(pred, gt, **kw)
