"""A frame message's image, and the small pictures the viewer polls: pure functions of the bytes
and the camera, so the session's workers stay short.

``decode_frame`` reads the header first, so nothing too large or of the wrong shape is ever
decoded; ``preview_image`` encodes the newest frame or depth when a viewer asks.
"""

from __future__ import annotations

import cv2
import numpy as np

from colde_core.camera import MAX_CAMERA_SIDE
from colde_core.imageheader import HeaderError, read_header
from colde_core.types import Intrinsics

ASPECT_TOLERANCE = 0.01
"""A frame of another size is scaled to the camera's when its aspect ratio is within this."""


def decode_frame(data: bytes, cam: Intrinsics) -> tuple[np.ndarray | None, str, list[int] | None]:
    """(RGB at the camera's size, "", the size it was scaled from or None) or (None, why it was
    refused, None)."""
    resized_from = None
    try:
        header = read_header(data)
    except HeaderError as e:
        return None, str(e), None
    if max(header.width, header.height) > MAX_CAMERA_SIDE:
        return (
            None,
            f"frame is {header.width}x{header.height}: larger than {MAX_CAMERA_SIDE} "
            "pixels a side; nothing was decoded",
            None,
        )
    if abs(header.width / header.height - cam.width / cam.height) > ASPECT_TOLERANCE * cam.width / cam.height:
        return (
            None,
            f"frame is {header.width}x{header.height}, the session's camera "
            f"is {cam.width}x{cam.height}: aspect ratios differ by more than "
            "1%",
            None,
        )
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # gray, 16-bit, alpha, CMYK -> 8-bit BGR
    if bgr is None:
        return (
            None,
            f"undecodable {header.format.upper()} ({header.width}x{header.height}): the data is corrupt or truncated",
            None,
        )
    if bgr.shape[:2] != (cam.height, cam.width):
        resized_from = [int(bgr.shape[1]), int(bgr.shape[0])]
        interp = cv2.INTER_AREA if bgr.shape[1] > cam.width else cv2.INTER_LINEAR
        bgr = cv2.resize(bgr, (cam.width, cam.height), interpolation=interp)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "", resized_from


def preview_image(latest: tuple[int, np.ndarray, np.ndarray | None], part: str) -> tuple[int, bytes] | None:
    """(index, JPEG of the frame) for "frame", (index, colour PNG of the depth) for "depth", at most
    320 pixels wide; None without a depth."""
    index, rgb, depth = latest
    h, w = rgb.shape[:2]
    scale = min(1.0, 320 / w)
    size = (max(1, int(w * scale)), max(1, int(h * scale)))
    if part == "frame":
        small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        return index, cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])[
            1
        ].tobytes()
    if depth is None:
        return None
    d = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
    ok = d > 0
    lo, hi = (np.percentile(d[ok], 2), np.percentile(d[ok], 98)) if ok.any() else (0.0, 1.0)
    norm = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    colour = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_TURBO)
    colour[~ok] = 0
    return index, cv2.imencode(".png", colour)[1].tobytes()
