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


def test_depth_boundary_errors_find_a_fold_step_and_grow_as_it_is_smeared_or_moved():
    """iBims-1's DBE on occlusion edges: zero for the truth itself, the shift in pixels for a step in
    the wrong place, the 10-pixel cap for a smooth blob that has no step at all, and a step that was
    predicted at half the resolution and upsampled still counts as found."""
    import cv2

    from colde_core.metrics import DBE_MAX_PX, depth_boundary_errors, depth_edges

    gt = np.full((64, 80), 40.0, np.float32)
    gt[:, 40:] = 20.0  # a fold's crest (20 mm) in front of the wall behind it (40 mm)
    wall = np.fromfunction(lambda y, x: 30.0 + 0.2 * x, (64, 80), dtype=np.float32)  # a smooth slope
    assert depth_edges(gt).any(0).nonzero()[0].tolist() == [39, 40] and not depth_edges(wall).any()
    assert depth_boundary_errors(gt, gt) == {"dbe_acc": 0.0, "dbe_comp": 0.0}
    moved = np.roll(gt, 4, axis=1)
    moved[:, :4] = 40.0
    assert depth_boundary_errors(moved, gt)["dbe_comp"] == pytest.approx(3.5, abs=0.6)
    blob = depth_boundary_errors(cv2.GaussianBlur(gt, (0, 0), 8), gt)
    assert blob == {"dbe_acc": DBE_MAX_PX, "dbe_comp": DBE_MAX_PX}
    half = cv2.resize(cv2.resize(gt, (40, 32), interpolation=cv2.INTER_AREA), (80, 64), interpolation=cv2.INTER_LINEAR)
    assert depth_boundary_errors(half, gt)["dbe_comp"] <= 1.0
    assert np.isnan(depth_boundary_errors(gt, wall)["dbe_acc"])  # no true edge: nothing to score
    assert depth_boundary_errors(gt * 3.7, gt) == {"dbe_acc": 0.0, "dbe_comp": 0.0}  # scale does not matter
