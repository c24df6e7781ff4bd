import numpy as np
import pytest

from colde_core.metrics import depth_metrics, mean_metrics


def test_perfect_and_scaled_predictions_score_perfectly():
    gt = np.random.default_rng(0).uniform(5, 80, (20, 30))
    for pred in (gt, 0.37 * gt):  # median scaling removes the unknown scale
        m = depth_metrics(pred, gt)
        assert m["abs_rel"] < 1e-12 and m["rmse"] < 1e-9 and m["a1"] == 1.0
    assert np.isclose(depth_metrics(0.5 * gt, gt)["scale"], 2.0)


def test_known_values():
    gt = np.array([[10.0, 20.0], [40.0, 0.0]])  # 0 = no ground truth, not counted
    pred = np.array([[10.0, 30.0], [40.0, 5.0]])
    m = depth_metrics(pred, gt, median_scaling=False)
    assert np.isclose(m["abs_rel"], (0 + 0.5 + 0) / 3)
    assert np.isclose(m["sq_rel"], (100 / 20) / 3)
    assert np.isclose(m["rmse"], np.sqrt(100 / 3))
    assert np.isclose(m["a1"], 2 / 3) and m["a2"] == 1.0  # 30 / 20 = 1.5 < 1.5625
    assert np.isclose(m["rmse_log"], np.sqrt(np.log(1.5) ** 2 / 3))


def test_depth_cap_and_errors():
    gt = np.array([10.0, 150.0])
    pred = np.array([10.0, 10.0])
    assert depth_metrics(pred, gt, max_depth=100)["abs_rel"] == 0.0  # 150 mm is beyond the cap
    with pytest.raises(ValueError, match="differ in shape"):
        depth_metrics(pred, gt[:1])
    with pytest.raises(ValueError, match="no pixel"):
        depth_metrics(pred, np.zeros(2))
    rows = [
        depth_metrics(gt[:1], gt[:1]),
        depth_metrics(np.array([20.0, 10.0]), np.array([10.0, 10.0]), median_scaling=False),
    ]
    assert np.isclose(mean_metrics(rows)["abs_rel"], 0.25)


def test_the_precision_gate_allows_0_005_abs_rel_and_1_degree():
    from colde_core.evaluate import precision_gate

    fp32 = {"abs_rel": 0.1390, "normal_median_deg": 26.44}
    near = precision_gate(fp32, {"abs_rel": 0.1430, "normal_median_deg": 27.3})
    assert (
        near["pass"] and near["diff_abs_rel"] == pytest.approx(0.004) and near["diff_normal_deg"] == pytest.approx(0.86)
    )
    assert not precision_gate(fp32, {"abs_rel": 0.1450, "normal_median_deg": 26.44})["pass"]  # Abs Rel 0.006 worse
    assert not precision_gate(fp32, {"abs_rel": 0.1390, "normal_median_deg": 25.2})[
        "pass"
    ]  # normals 1.24 deg off, either way
