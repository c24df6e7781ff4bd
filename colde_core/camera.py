"""The camera object and ``camera.json``: the one reader and the one writer of that format.

The camera object (docs/api.md) is what a session's body carries and what camera.json holds
beside ``format``, ``version`` and ``fps``: ``width``, ``height``, ``K``, ``distortion`` and the
optional field-of-view ``mask``. Reading is strict and every error names the field.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np

from colde_core.imageheader import HeaderError, read_header
from colde_core.types import Distortion, Intrinsics

FORMAT = "colde-seq"
VERSION = 1
MAX_CAMERA_SIDE = 4096
"""Largest camera width or height accepted (and largest frame side decoded)."""
CAMERA_FIELDS = ("width", "height", "K", "distortion", "mask")


def _size(value, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(
            f"camera.{key}: expected a whole number of pixels, got "
            f"{json.dumps(value) if _jsonable(value) else type(value).__name__}"
        )
    if not 16 <= value <= MAX_CAMERA_SIDE:
        raise ValueError(f"camera.{key}: must be within 16 and {MAX_CAMERA_SIDE} pixels, got {value}")
    return value


def _jsonable(value) -> bool:
    try:
        json.dumps(value, allow_nan=True)
        return True
    except (TypeError, ValueError):
        return False


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: expected a number, got {type(value).__name__}")
    x = float(value)
    if not np.isfinite(x):
        raise ValueError(f"{where}: expected a finite number, got {x}")
    return x


def camera_from_json(value: dict) -> Intrinsics:
    """The contract's camera object -> Intrinsics; errors name the field.

    Strict: sizes are whole numbers within 16..MAX_CAMERA_SIDE (not booleans or fractions), K is
    3x3 of finite numbers with fx, fy giving a field of view between 1 and 179 degrees and the
    principal point inside the image, and distortion coefficients are numbers of a valid count."""
    if not isinstance(value, dict):
        raise ValueError("camera: expected an object {width, height, K, distortion?, mask?}")
    unknown = sorted(set(value) - {"width", "height", "K", "distortion", "mask"})
    if unknown:
        raise ValueError(f"camera: unknown field(s) {unknown}; known: K, distortion, height, mask, width")
    for key in ("width", "height", "K"):
        if key not in value:
            raise ValueError(f"camera.{key}: missing")
    width, height = _size(value["width"], "width"), _size(value["height"], "height")
    rows = value["K"]
    if not isinstance(rows, list) or len(rows) != 3 or not all(isinstance(r, list) and len(r) == 3 for r in rows):
        raise ValueError("camera.K: expected a 3x3 list of numbers")
    K = np.array([[_number(x, f"camera.K[{i}][{j}]") for j, x in enumerate(r)] for i, r in enumerate(rows)])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for name, f, side in (("fx", fx, width), ("fy", fy, height)):
        if not side / (2 * np.tan(np.radians(89.5))) <= f <= side / (2 * np.tan(np.radians(0.5))):
            raise ValueError(f"camera.K: {name} = {f:g} gives a field of view outside 1..179 degrees for {side} pixels")
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise ValueError(f"camera.K: principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image")
    distortion = value.get("distortion")
    if distortion is not None:
        if not isinstance(distortion, dict) or not isinstance(distortion.get("coeffs"), list):
            raise ValueError('camera.distortion: expected null or {"model": "opencv" | "fisheye", "coeffs": [numbers]}')
        for i, c in enumerate(distortion["coeffs"]):
            _number(c, f"camera.distortion.coeffs[{i}]")
    try:
        distortion = Distortion.from_json(distortion)
    except ValueError as e:
        raise ValueError(f"camera.distortion: {e}") from None
    if "mask" in value:
        check_mask(value["mask"], width, height)  # validated here; the Reconstruction applies it
    try:
        return Intrinsics(width, height, K, distortion)
    except ValueError as e:
        raise ValueError(f"camera: {e}") from None


def check_mask(mask, width: int, height: int) -> dict | None:
    """camera.mask, checked: ``{"circle": [cx, cy, r]}`` in pixels, or ``{"png": "<base64 PNG>"}``
    (8-bit, the camera's size, nonzero = image; over HTTP the PNG's bytes travel in the body)."""
    if mask is None:
        return None
    if isinstance(mask, dict) and set(mask) == {"png"}:
        mask_pixels(mask, width, height)
        return mask
    if (
        not isinstance(mask, dict)
        or set(mask) != {"circle"}
        or not isinstance(mask["circle"], list)
        or len(mask["circle"]) != 3
    ):
        raise ValueError('camera.mask: expected {"circle": [cx, cy, r]} in pixels or {"png": "<base64 PNG>"}')
    cx, cy, r = (_number(x, "camera.mask.circle") for x in mask["circle"])
    if not (0 <= cx <= width and 0 <= cy <= height and 0 < r <= 2 * max(width, height)):
        raise ValueError(f"camera.mask.circle: ({cx:g}, {cy:g}, {r:g}) does not fit a {width}x{height} image")
    return {"circle": [cx, cy, r]}


def mask_pixels(mask: dict | None, width: int, height: int) -> np.ndarray | None:
    """A checked camera.mask -> (H, W) bool, True inside the field of view."""
    if mask is None:
        return None
    if "circle" in mask:
        cx, cy, r = mask["circle"]
        v, u = np.mgrid[0:height, 0:width]
        return (u - cx) ** 2 + (v - cy) ** 2 <= r * r
    import base64
    import binascii

    data = mask["png"]
    if not isinstance(data, str) or len(data) > 4 * MAX_CAMERA_SIDE * MAX_CAMERA_SIDE // 3 + 4:
        raise ValueError("camera.mask.png: expected the mask PNG's bytes as base64 text")
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise ValueError("camera.mask.png: not base64 text") from None
    try:
        header = read_header(raw)
    except HeaderError as e:
        raise ValueError(f"camera.mask.png: {e}") from None
    if (header.format, header.width, header.height) != ("png", width, height):
        raise ValueError(
            f"camera.mask.png: expected a {width}x{height} PNG, got a {header.width}x{header.height} "
            f"{header.format.upper()}"
        )
    pixels = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_GRAYSCALE)
    if pixels is None:
        raise ValueError("camera.mask.png: undecodable PNG")
    if not (pixels > 0).any():
        raise ValueError("camera.mask.png: every pixel is outside the field of view")
    return pixels > 0


def camera_to_json(cam: Intrinsics, mask: dict | None = None) -> dict:
    """The camera object; ``mask``, when given, is written as it came (circle or PNG)."""
    out = {
        "width": cam.width,
        "height": cam.height,
        "K": cam.K.tolist(),
        "distortion": cam.distortion.to_json() if cam.distortion else None,
    }
    if mask is not None:
        out["mask"] = mask
    return out


def camera_file_json(intrinsics: Intrinsics, fps: float, mask: dict | None = None, **extra) -> dict:
    """The whole camera.json of a colde-seq folder: format, version, the camera object, fps and
    any further fields (the phantom's ``surveyed_distance_mm``, ...)."""
    return {"format": FORMAT, "version": VERSION, **camera_to_json(intrinsics, mask), "fps": fps, **extra}


def read_camera_json(path: str | Path) -> tuple[Intrinsics, dict]:
    """Intrinsics and the whole dict from a camera.json, its camera fields read as strictly as
    a session's body; a ValueError names the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing (every colde-seq folder needs camera.json)")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object")
    if meta.get("format", FORMAT) != FORMAT or meta.get("version", VERSION) != VERSION:
        raise ValueError(
            f"{path}: format {meta.get('format')!r} version {meta.get('version')!r} is not {FORMAT!r} version {VERSION}"
        )
    fields = {k: meta[k] for k in CAMERA_FIELDS if k in meta}
    mask = fields.get("mask")
    if isinstance(mask, dict) and isinstance(mask.get("png"), str) and mask["png"].lower().endswith(".png"):
        file = path.parent / mask["png"]  # in a sequence folder the PNG is a file beside camera.json
        if not file.is_file():
            raise ValueError(f"{path}: camera.mask.png: {file} not found")
        fields["mask"] = {"png": base64.b64encode(file.read_bytes()).decode()}
        meta = {**meta, "mask": fields["mask"]}
    try:
        intrinsics = camera_from_json(fields)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return intrinsics, meta


def read_camera_mask(path: str | Path) -> np.ndarray | None:
    """The field of view a camera.json gives, (H, W) bool, or None."""
    intrinsics, meta = read_camera_json(path)
    return mask_pixels(meta.get("mask"), intrinsics.width, intrinsics.height)


def horizontal_fov_deg(width: int, K: np.ndarray) -> float:
    """A pinhole's horizontal field of view: the wider of the two sides of the principal point."""
    half = max(K[0, 2] + 0.5, width - 0.5 - K[0, 2])
    return float(2 * np.degrees(np.arctan(half / K[0, 0])))


def narrowed_K(intrinsics: Intrinsics, max_fov_deg: float | None) -> np.ndarray:
    """K of the pinhole the frames are undistorted to: the camera's own K, or where its
    horizontal field of view is wider than ``max_fov_deg`` (by over half a degree), the same principal point with the
    focal length (both axes alike) that spans ``max_fov_deg``."""
    K = np.array(intrinsics.K, np.float64)
    if max_fov_deg is None or horizontal_fov_deg(intrinsics.width, K) <= max_fov_deg + 0.5:  # (half a degree: rounding)
        return K
    half = max(K[0, 2] + 0.5, intrinsics.width - 0.5 - K[0, 2])
    gain = half / np.tan(np.radians(max_fov_deg) / 2) / K[0, 0]
    out = K.copy()
    out[0, 0] *= gain
    out[1, 1] *= gain
    return out


def camera_fov_deg(camera: dict | None) -> float | None:
    """The horizontal field of view of a camera object (model.json's ``camera``: the camera a
    model was trained with), or None where it gives none."""
    if not isinstance(camera, dict) or "K" not in camera or "width" not in camera:
        return None
    return horizontal_fov_deg(int(camera["width"]), np.asarray(camera["K"], np.float64))
