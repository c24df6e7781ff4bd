"""colde-calibrate on checkerboard views rendered through a known lens, and the guess from a
clip's round field of view."""

import json

import cv2
import numpy as np
import pytest

from colde_core.calibrate import main as calibrate_main
from colde_core.fovmask import detect_fov

W, H, SQUARE = 480, 360, 5.0
K = np.array([[300.0, 0, 243.0], [0, 300.0, 177.0], [0, 0, 1]])
PINHOLE = np.array([-0.28, 0.09, 0.0008, -0.0005, 0.0])
FISHEYE = np.array([0.05, -0.02, 0.004, -0.001])


def rotation(rx, ry, rz):
    return cv2.Rodrigues(np.radians([rx, ry, rz]))[0]


def render_board(R, t, model: str, ss: int = 2) -> np.ndarray:
    """A 10 x 7 checkerboard (9 x 6 inner corners) seen through K and the lens, supersampled."""
    v, u = np.mgrid[0 : H * ss, 0 : W * ss]
    pix = np.stack([(u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5], -1).reshape(-1, 1, 2).astype(np.float64)
    if model == "fisheye":
        norm = cv2.fisheye.undistortPoints(pix, K, FISHEYE).reshape(-1, 2)
    else:
        norm = cv2.undistortPoints(
            pix, K, PINHOLE, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        ).reshape(-1, 2)
    rays = np.concatenate([norm, np.ones((len(norm), 1))], 1)
    o = -R.T @ t
    d = rays @ R  # R^T ray, row-wise
    lam = -o[2] / d[:, 2]
    a, b = o[0] + lam * d[:, 0], o[1] + lam * d[:, 1]
    i, j = np.floor(a / SQUARE), np.floor(b / SQUARE)
    on_board = (i >= 0) & (i < 10) & (j >= 0) & (j < 7) & (lam > 0)
    value = np.where(on_board, np.where((i + j) % 2 == 0, 20.0, 235.0), 235.0)
    img = value.reshape(H * ss, W * ss)
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def board_views(model: str, n: int = 10):
    rng = np.random.default_rng(4)
    views = []
    centre = np.array([4.5 * SQUARE, 3.0 * SQUARE, 0.0])  # middle of the inner-corner grid, board frame
    for k in range(n):
        R = rotation(rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-20, 20))
        target = np.array([rng.uniform(-18, 18), rng.uniform(-12, 12), rng.uniform(80, 100)])
        views.append(render_board(R, target - R @ centre, model))
    return views


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_calibrate_recovers_the_rendered_camera(tmp_path, model, capsys):
    folder = tmp_path / "board"
    folder.mkdir()
    for k, img in enumerate(board_views(model)):
        cv2.imwrite(str(folder / f"{k:03d}.png"), img)
    out = tmp_path / "camera.json"
    assert (
        calibrate_main(
            [
                str(folder),
                "--out",
                str(out),
                "--board",
                "9x6",
                "--square-mm",
                str(SQUARE),
                "--model",
                model,
                "--every",
                "1",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    cam = json.loads(out.read_text())
    Kc = np.array(cam["K"])
    assert Kc[0, 0] == pytest.approx(K[0, 0], rel=0.01) and Kc[1, 1] == pytest.approx(K[1, 1], rel=0.01)
    assert abs(Kc[0, 2] - K[0, 2]) < 2 and abs(Kc[1, 2] - K[1, 2]) < 2
    assert cam["distortion"]["model"] == ("fisheye" if model == "fisheye" else "opencv")
    assert cam["calibration"]["rms_px"] < 0.5 and "RMS reprojection error" in printed
    # the recovered lens maps points as the true one does where the boards were
    pts = np.array([[[133.0, 97.0]], [[353.0, 257.0]], [[243.0, 90.0]], [[140.0, 250.0]]])  # where the boards were
    D = np.array(cam["distortion"]["coeffs"])
    if model == "fisheye":
        a, b = cv2.fisheye.undistortPoints(pts, K, FISHEYE), cv2.fisheye.undistortPoints(pts, Kc, D)
    else:
        a, b = cv2.undistortPoints(pts, K, PINHOLE), cv2.undistortPoints(pts, Kc, D)
    assert np.abs(a - b).max() * K[0, 0] < 2.0  # within 2 px at the focal length


def test_no_board_is_a_clear_error(tmp_path, capsys):
    folder = tmp_path / "blank"
    folder.mkdir()
    for k in range(5):
        cv2.imwrite(str(folder / f"{k:03d}.png"), np.full((H, W, 3), 128, np.uint8))
    assert calibrate_main([str(folder), "--out", str(tmp_path / "c.json"), "--every", "1"]) == 2
    assert "the board was found in 0 frames" in capsys.readouterr().err


def scope_frames(n=12, cx=250.0, cy=170.0, r=150.0, overlay=True):
    """Round-view frames with moving texture, a black border and a burnt-in label."""
    rng = np.random.default_rng(1)
    v, u = np.mgrid[0:H, 0:W]
    inside = (u - cx) ** 2 + (v - cy) ** 2 <= r * r
    frames = []
    for k in range(n):
        tex = cv2.GaussianBlur(rng.uniform(60, 220, (H, W)).astype(np.float32), (0, 0), 3)
        img = np.zeros((H, W, 3), np.uint8)
        img[inside] = np.stack([tex, 0.6 * tex, 0.5 * tex], -1)[inside].astype(np.uint8)
        if overlay:
            cv2.putText(img, "12:04:33", (300, 60), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
        frames.append(img)
    return frames, inside


def test_the_field_of_view_and_a_burnt_in_overlay_are_found():
    frames, inside = scope_frames()
    fov = detect_fov(frames)
    cx, cy, r = fov.circle
    assert abs(cx - 250) < 1.5 and abs(cy - 170) < 1.5 and abs(r - 150) < 1.5
    assert fov.mask[inside].mean() > 0.95 and not fov.mask[~inside].any()  # less the clock and a 1.5 px rim
    clock = (frames[0] == 255).all(axis=2)
    assert clock.sum() > 300 and 0 < fov.overlay_fraction < 0.05 and not fov.mask[clock].any()  # the clock is out


def test_guess_writes_a_fisheye_spanning_the_circle(tmp_path):
    frames, _ = scope_frames(overlay=False)
    folder = tmp_path / "clip"
    folder.mkdir()
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{k:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    out = tmp_path / "camera.json"
    assert calibrate_main([str(folder), "--out", str(out), "--guess", "--fov", "140", "--every", "1"]) == 0
    cam = json.loads(out.read_text())
    assert cam["distortion"] == {"model": "fisheye", "coeffs": [0.0, 0.0, 0.0, 0.0]}
    assert cam["K"][0][0] == pytest.approx(150 / np.radians(70), rel=0.02)
    assert cam["mask"]["circle"] == pytest.approx([250, 170, 150], abs=1.5)
