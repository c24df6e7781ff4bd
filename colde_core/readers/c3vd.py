"""Reader for C3VD sequences (Bobrow et al., 2023), converted to our conventions in memory.

Layout: ``NNNN_color.png`` frames, optional ``NNNN_depth.tiff`` (16-bit, 0..65535 over
0..100 mm, the scaling our format shares) and ``NNNN_normals.tiff`` (16-bit RGB,
(n + 1) / 2), and ``pose.txt``: one camera-to-world pose per line, 16 comma-separated
values of the 4x4 matrix in column-major order (so the row-major reshape is transposed),
translation in mm.

Calibration: C3VD's ``cam.txt`` is Scaramuzza's omnidirectional model, 11 numbers
``width height cx cy a0 a2 a3 a4 c d e``: a sensor point (x', y') at radius rho has the ray
``(x', y', a0 + a2 rho^2 + a3 rho^3 + a4 rho^4)`` and sits at pixel
``(c x' + d y' + cx, e x' + y' + cy)``. We read x first (columns), and take the ray's z
forward whatever a0's sign. Frames, depth and normals are resampled into the pinhole camera
with focal length |a0| and the same principal point, so everything downstream is pinhole.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from colde_core.readers.base import (
    DatasetError,
    Sequence,
    numbered_files,
    read_rgb,
    read_uint16,
)
from colde_core.seqio import decode_depth, decode_normals
from colde_core.types import Frame, Intrinsics

_NUMBER = re.compile(r"^(\d+)_")


def _index(path: Path) -> int:
    m = _NUMBER.match(path.name)
    if not m:
        raise DatasetError(f"{path}: C3VD files are named NNNN_color.png, NNNN_depth.tiff ...")
    return int(m.group(1))


class OmniCamera:
    """Scaramuzza's omnidirectional camera as C3VD's cam.txt gives it."""

    def __init__(self, path: Path) -> None:
        try:
            values = [float(x) for x in path.read_text().split()]
        except (OSError, ValueError) as e:
            raise DatasetError(f"{path}: cannot read C3VD calibration ({e})") from None
        if len(values) != 11:
            raise DatasetError(f"{path}: expected 11 numbers 'width height cx cy a0 a2 a3 a4 c d e', got {len(values)}")
        self.width, self.height = int(values[0]), int(values[1])
        self.cx, self.cy = values[2], values[3]
        a0, a2, a3, a4 = values[4:8]
        sign = -1.0 if a0 < 0 else 1.0
        self.poly = sign * np.array([a0, 0.0, a2, a3, a4])  # coefficients of rho^0 .. rho^4
        self.c, self.d, self.e = values[8:11]
        if self.poly[0] <= 0:
            raise DatasetError(f"{path}: a0 must be non-zero (it is the focal length at the centre)")

    @property
    def focal(self) -> float:
        return float(self.poly[0])

    def pinhole(self) -> Intrinsics:
        K = np.array([[self.focal, 0, self.cx], [0, self.focal, self.cy], [0, 0, 1.0]])
        return Intrinsics(self.width, self.height, K)

    def project(self, rays: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of camera-frame directions (..., 3) with z > 0."""
        x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
        r = np.hypot(x, y) / z  # tan of the angle off the axis
        rho_table = np.linspace(0.0, 2.0 * np.hypot(self.width, self.height), 4096)
        z_table = np.polyval(self.poly[::-1], rho_table)
        ok = z_table > 0
        r_table = np.where(ok, rho_table / np.where(ok, z_table, 1.0), np.inf)
        r_table = np.maximum.accumulate(r_table)  # monotonic for interpolation
        rho = np.interp(r, r_table, rho_table)
        norm = np.hypot(x, y)
        scale = np.where(norm > 0, rho / np.maximum(norm, 1e-12), 0.0)
        xs, ys = x * scale, y * scale
        return np.stack([self.c * xs + self.d * ys + self.cx, self.e * xs + ys + self.cy], axis=-1)

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps from the pinhole image back into the omnidirectional one."""
        K = self.pinhole().K
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
        pix = self.project(rays).astype(np.float32)
        return pix[..., 0], pix[..., 1]


def find_calibration(root: Path) -> Path:
    candidates = [root / "cam.txt", root.parent / "cam.txt", root.parent / "calibration" / "cam.txt"]
    for c in candidates:
        if c.is_file():
            return c
    raise DatasetError(f"{root}: no C3VD calibration found; looked for " + ", ".join(str(c) for c in candidates))


class C3VDSequence(Sequence):
    def __init__(self, root: str | Path, calibration: str | Path | None = None, fps: float = 30.0) -> None:
        self.root = Path(root)
        self.name = self.root.name
        self.fps = fps
        self.camera = OmniCamera(Path(calibration) if calibration else find_calibration(self.root))
        self.intrinsics = self.camera.pinhole()
        self.map_x, self.map_y = self.camera.undistort_maps()
        self.rgb_files = numbered_files(self.root, "*_color.*", _index)
        if not self.rgb_files:
            raise DatasetError(f"{self.root}: no C3VD frames (NNNN_color.png)")
        self.depth_files = numbered_files(self.root, "*_depth.*", _index) or None
        self.normal_files = numbered_files(self.root, "*_normals.*", _index) or None
        for files, what in ((self.depth_files, "depth"), (self.normal_files, "normals")):
            if files is not None and len(files) != len(self.rgb_files):
                raise DatasetError(f"{self.root}: {len(files)} {what} files for {len(self.rgb_files)} colour frames")
        self.has_depth, self.has_normals = self.depth_files is not None, self.normal_files is not None
        self.poses = self._read_poses(self.root / "pose.txt")
        self.has_poses = self.poses is not None

    def _read_poses(self, path: Path) -> np.ndarray | None:
        if not path.is_file():
            return None
        poses = []
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                values = [float(x) for x in line.replace(",", " ").split()]
            except ValueError as e:
                raise DatasetError(f"{path}:{lineno}: not a number ({e})") from None
            if len(values) != 16:
                raise DatasetError(f"{path}:{lineno}: expected 16 values (a column-major 4x4 pose), got {len(values)}")
            poses.append(np.array(values).reshape(4, 4).T)
        if len(poses) != len(self.rgb_files):
            raise DatasetError(f"{path}: has {len(poses)} poses for {len(self.rgb_files)} frames")
        return np.array(poses)

    def __len__(self) -> int:
        return len(self.rgb_files)

    def _remap(self, image: np.ndarray, nearest: bool) -> np.ndarray:
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(image, self.map_x, self.map_y, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def _load_rgb(self, index: int) -> np.ndarray:
        return self._remap(read_rgb(self.rgb_files[index], (self.camera.width, self.camera.height)), nearest=False)

    def _load(self, index: int) -> Frame:
        size = (self.camera.width, self.camera.height)
        rgb = self._load_rgb(index)
        depth = normals = None
        if self.depth_files:
            depth = decode_depth(self._remap(read_uint16(self.depth_files[index], 1, size), nearest=True))
        if self.normal_files:
            normals = decode_normals(self._remap(read_uint16(self.normal_files[index], 3, size), nearest=True))
        pose = self.poses[index] if self.poses is not None else None
        return Frame(index, rgb, depth, normals, pose, timestamp_s=index / self.fps)
