"""``colde-calibrate``: a camera.json from a checkerboard clip, or a documented guess without one.

    colde-calibrate board.mp4 --board 9x6 --square-mm 5 --model fisheye --out camera.json
    colde-calibrate my_clip.mp4 --guess --fov 140 --out camera.json

With a board: OpenCV finds the inner corners in every ``--every``-th frame, keeps up to
``--max-views`` views spread over the clip, and fits the pinhole model with OpenCV's
distortion (k1 k2 p1 p2 k3) or the fisheye model (k1..k4); the RMS reprojection error is
printed and written into camera.json (``calibration.rms_px``).

Without one (``--guess``): the scope's round field of view is found from the clip (the black
border; ``colde_core.fovmask``), and the lens is taken as an equidistant fisheye whose circle
spans ``--fov`` degrees (colonoscopes: 140-170): focal length = radius / (fov / 2 in radians),
principal point at the circle's centre, the circle as camera.json's ``mask``. A usable start,
not a calibration: expect sizes off by 10-20%.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from colde_core.camera import camera_file_json
from colde_core.fovmask import detect_fov
from colde_core.types import Distortion, Intrinsics


class CalibrationError(ValueError):
    """The clip cannot be calibrated (no board found, too few views); the message says why."""


def frames_of(path: str | Path, every: int = 1, limit: int | None = None):
    """(index, BGR image) of a video file or a folder of images, every ``every``-th."""
    path = Path(path)
    if path.is_dir():
        files = sorted(
            p for p in path.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
        )
        if not files:
            raise CalibrationError(f"{path}: no images")
        for i, f in enumerate(files[::every]):
            if limit is not None and i >= limit:
                return
            image = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if image is None:
                raise CalibrationError(f"{f}: not a readable image")
            yield i * every, image
        return
    if not path.is_file():
        raise CalibrationError(f"{path}: no such file or folder")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CalibrationError(f"{path}: not a video OpenCV can read")
    try:
        i = n = 0
        while True:
            ok, image = cap.read()
            if not ok:
                return
            if i % every == 0:
                yield i, image
                n += 1
                if limit is not None and n >= limit:
                    return
            i += 1
    finally:
        cap.release()


def fps_of(path: str | Path, default: float = 30.0) -> float:
    if Path(path).is_dir():
        return default
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return float(fps) if fps and np.isfinite(fps) and fps > 0 else default


def find_corners(images, board: tuple[int, int]) -> tuple[list[np.ndarray], list[int], tuple[int, int]]:
    """Sub-pixel inner corners (n, 1, 2) float32 of each image where the whole board is found."""
    found, used, size = [], [], None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    for index, image in images:
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if size is None:
            size = (grey.shape[1], grey.shape[0])
        elif (grey.shape[1], grey.shape[0]) != size:
            raise CalibrationError(
                f"frame {index} is {grey.shape[1]}x{grey.shape[0]}, the first was {size[0]}x{size[1]}"
            )
        ok, corners = cv2.findChessboardCorners(
            grey, board, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok:
            continue
        found.append(cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria))
        used.append(index)
    if size is None:
        raise CalibrationError("the clip has no frames")
    return found, used, size


def calibrate(
    corners: list[np.ndarray], board: tuple[int, int], square_mm: float, size: tuple[int, int], model: str = "pinhole"
) -> tuple[Intrinsics, float, list[float]]:
    """(camera, RMS reprojection error px, per-view RMS px) from the views' corners."""
    if len(corners) < 4:
        raise CalibrationError(
            f"the board was found in {len(corners)} frames; at least 4 are "
            "needed (tilt it, fill the view, keep it sharp)"
        )
    grid = np.zeros((board[0] * board[1], 3), np.float32)
    grid[:, :2] = np.mgrid[0 : board[0], 0 : board[1]].T.reshape(-1, 2) * square_mm
    if model == "fisheye":
        objects = [grid.reshape(-1, 1, 3).astype(np.float64) for _ in corners]
        images = [c.reshape(-1, 1, 2).astype(np.float64) for c in corners]
        K, D = np.zeros((3, 3)), np.zeros((4, 1))
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            objects,
            images,
            size,
            K,
            D,
            flags=flags,
            criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-9),
        )
        distortion = Distortion("fisheye", tuple(float(x) for x in D.ravel()))
        views = []
        for obj, img, r, t in zip(objects, images, rvecs, tvecs):
            proj, _ = cv2.fisheye.projectPoints(obj, r, t, K, D)
            views.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1)))))
    elif model == "pinhole":
        objects = [grid for _ in corners]
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera(objects, corners, size, None, None)
        distortion = Distortion("opencv", tuple(float(x) for x in D.ravel()[:5]))
        views = []
        for obj, img, r, t in zip(objects, corners, rvecs, tvecs):
            proj, _ = cv2.projectPoints(obj, r, t, K, D)
            views.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1)))))
    else:
        raise CalibrationError(f"model {model!r} is not pinhole or fisheye")
    return Intrinsics(size[0], size[1], np.asarray(K, np.float64), distortion), float(rms), views


def guess_camera(images, fov_deg: float) -> tuple[Intrinsics, dict]:
    """An equidistant fisheye spanning ``fov_deg`` over the field-of-view circle found in the clip."""
    if not 30.0 <= fov_deg <= 200.0:
        raise CalibrationError(f"--fov {fov_deg}: expected the lens's full field of view in degrees, 30-200")
    frames = [image for _, image in images]
    if not frames:
        raise CalibrationError("the clip has no frames")
    h, w = frames[0].shape[:2]
    fov = detect_fov([cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in frames])
    cx, cy, r = fov.circle if fov.circle is not None else ((w - 1) / 2, (h - 1) / 2, 0.5 * np.hypot(w, h))
    f = r / np.radians(fov_deg / 2)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    mask = {"circle": [float(cx), float(cy), float(r)]} if fov.circle is not None else None
    return Intrinsics(w, h, K, Distortion("fisheye", (0.0, 0.0, 0.0, 0.0))), mask


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="colde-calibrate",
        description="Write camera.json from a checkerboard clip (OpenCV), or guess one from a clip's field of view.",
    )
    p.add_argument("input", help="video file or folder of images")
    p.add_argument("--out", required=True, help="camera.json to write")
    p.add_argument("--board", default="9x6", help="inner corners of the checkerboard, COLSxROWS (default %(default)s)")
    p.add_argument("--square-mm", type=float, default=5.0, help="checker square size in mm (default %(default)s)")
    p.add_argument(
        "--model",
        choices=("pinhole", "fisheye"),
        default="pinhole",
        help="pinhole with OpenCV's k1 k2 p1 p2 k3, or fisheye k1..k4 (wide scopes, 140 degrees and over)",
    )
    p.add_argument("--every", type=int, default=5, help="look at every n-th frame (default %(default)s)")
    p.add_argument("--max-views", type=int, default=40, help="views used, spread over the clip (default %(default)s)")
    p.add_argument("--guess", action="store_true", help="no board: guess from the clip's round field of view and --fov")
    p.add_argument(
        "--fov",
        type=float,
        default=140.0,
        help="with --guess: the lens's full field of view, degrees (default %(default)s)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.every < 1 or args.max_views < 4:
            raise CalibrationError("--every must be at least 1 and --max-views at least 4")
        fps = fps_of(args.input)
        if args.guess:
            cam, mask = guess_camera(frames_of(args.input, args.every, limit=60), args.fov)
            extra = {"calibration": {"method": "guess", "fov_deg": args.fov}}
            print(
                f"guessed: equidistant fisheye, {args.fov:g} degrees over the "
                f"{'circle' if mask else 'frame diagonal'}: f = {cam.K[0, 0]:.1f} "
                f"px, centre ({cam.K[0, 2]:.1f}, {cam.K[1, 2]:.1f})"
            )
        else:
            try:
                cols, rows = (int(x) for x in args.board.lower().split("x"))
            except ValueError:
                raise CalibrationError(
                    f"--board {args.board!r}: expected inner corners as COLSxROWS, e.g. 9x6"
                ) from None
            corners, used, size = find_corners(frames_of(args.input, args.every), (cols, rows))
            if len(corners) > args.max_views:
                pick = np.linspace(0, len(corners) - 1, args.max_views).round().astype(int)
                corners, used = [corners[i] for i in pick], [used[i] for i in pick]
            cam, rms, views = calibrate(corners, (cols, rows), args.square_mm, size, args.model)
            mask = None
            extra = {
                "calibration": {
                    "method": f"checkerboard ({args.model})",
                    "views": len(corners),
                    "rms_px": rms,
                    "frames": used,
                }
            }
            print(
                f"{len(corners)} views; RMS reprojection error {rms:.3f} px (worst "
                f"view {max(views):.3f} px, frame {used[int(np.argmax(views))]})"
            )
            print(
                f"f = ({cam.K[0, 0]:.2f}, {cam.K[1, 1]:.2f}) px, centre ({cam.K[0, 2]:.2f}, "
                f"{cam.K[1, 2]:.2f}), {cam.distortion.model} {['%.4f' % c for c in cam.distortion.coeffs]}"
            )
    except CalibrationError as e:
        print(f"colde-calibrate: error: {e}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(camera_file_json(cam, fps, mask, **extra), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
