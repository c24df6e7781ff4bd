"""Reader for SimCol3D sequences (Rau et al., MICCAI 2022 challenge), in our conventions.

Layout: a scene folder ``SyntheticColon_X/`` holding ``cam.txt`` (K, 9 numbers row-major),
``SavedPosition_S1.txt`` (``tx ty tz`` per line, cm) and ``SavedRotationQuaternion_S1.txt``
(``qx qy qz qw`` per line), and the frames in ``Frames_S1/``: ``FrameBuffer_0000.png`` and
``Depth_0000.png`` (0..max over 0..20 cm; 16-bit, or 8-bit in some releases).

Unity's frame is left-handed with y up. Conjugating the pose by ``diag(1, -1, 1)``, as the
dataset's own scripts do, gives a right-handed world and an OpenCV camera (y down).
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from colde_core.geometry import make_pose, quat_to_matrix
from colde_core.readers.base import DatasetError, Sequence, numbered_files, read_rgb
from colde_core.types import Frame, Intrinsics

DEPTH_MAX_MM = 200.0
_FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])


def _index(path: Path) -> int:
    m = re.search(r"_(\d+)$", path.stem)
    if not m:
        raise DatasetError(f"{path}: SimCol3D files are named FrameBuffer_NNNN.png / Depth_NNNN.png")
    return int(m.group(1))


def unity_to_opencv(position_cm: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """``T_world_cam`` in mm, right-handed, OpenCV camera axes, from a Unity pose."""
    P = make_pose(quat_to_matrix(quat_xyzw), np.asarray(position_cm, dtype=np.float64) * 10.0)
    return _FLIP_Y @ P @ _FLIP_Y


def _read_table(path: Path, columns: int) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    try:
        rows = [[float(x) for x in line.split()] for line in path.read_text().splitlines() if line.strip()]
    except ValueError as e:
        raise DatasetError(f"{path}: not a number ({e})") from None
    for lineno, row in enumerate(rows, 1):
        if len(row) != columns:
            raise DatasetError(f"{path}:{lineno}: expected {columns} values, got {len(row)}")
    return np.array(rows).reshape(-1, columns)


class SimCol3DSequence(Sequence):
    def __init__(self, frames_dir: str | Path, fps: float = 30.0) -> None:
        self.root = Path(frames_dir)
        self.name = self.root.name
        self.fps = fps
        m = re.match(r"Frames_(\w+)$", self.root.name)
        if not m:
            raise DatasetError(f"{self.root}: a SimCol3D frames folder is named Frames_<trajectory>, like Frames_S1")
        traj = m.group(1)
        scene = self.root.parent
        self.rgb_files = numbered_files(self.root, "FrameBuffer_*", _index)
        if not self.rgb_files:
            raise DatasetError(f"{self.root}: no FrameBuffer_NNNN.png frames")
        self.depth_files = numbered_files(self.root, "Depth_*", _index) or None
        if self.depth_files is not None and len(self.depth_files) != len(self.rgb_files):
            raise DatasetError(f"{self.root}: {len(self.depth_files)} depth maps for {len(self.rgb_files)} frames")
        first = read_rgb(self.rgb_files[0])
        self.size = (first.shape[1], first.shape[0])
        K = _read_table(scene / "cam.txt", 9).reshape(3, 3) if (scene / "cam.txt").is_file() else None
        if K is None:
            raise DatasetError(f"{scene / 'cam.txt'}: missing (SimCol3D intrinsics)")
        try:
            self.intrinsics = Intrinsics(self.size[0], self.size[1], K)
        except ValueError as e:
            raise DatasetError(f"{scene / 'cam.txt'}: {e}") from None
        self.poses = None
        pos_path, rot_path = scene / f"SavedPosition_{traj}.txt", scene / f"SavedRotationQuaternion_{traj}.txt"
        if pos_path.is_file() or rot_path.is_file():
            pos, rot = _read_table(pos_path, 3), _read_table(rot_path, 4)
            if len(pos) != len(self.rgb_files) or len(rot) != len(self.rgb_files):
                raise DatasetError(
                    f"{scene}: {len(pos)} positions and {len(rot)} rotations for {len(self.rgb_files)} frames"
                )
            self.poses = np.array([unity_to_opencv(p, q) for p, q in zip(pos, rot)])
        self.has_depth, self.has_poses = self.depth_files is not None, self.poses is not None

    def __len__(self) -> int:
        return len(self.rgb_files)

    def _load_rgb(self, index: int) -> np.ndarray:
        return read_rgb(self.rgb_files[index], self.size)

    def _load(self, index: int) -> Frame:
        rgb = self._load_rgb(index)
        depth = None
        if self.depth_files:
            path = self.depth_files[index]
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise DatasetError(f"{path}: not a readable image")
            if raw.ndim == 3:
                raw = raw[..., 0]
            if (raw.shape[1], raw.shape[0]) != self.size:
                raise DatasetError(
                    f"{path}: depth is {raw.shape[1]} x {raw.shape[0]}, frames are {self.size[0]} x {self.size[1]}"
                )
            full = 65535.0 if raw.dtype == np.uint16 else 255.0
            depth = (raw.astype(np.float32) * np.float32(DEPTH_MAX_MM / full)).astype(np.float32)
        pose = self.poses[index] if self.poses is not None else None
        return Frame(index, rgb, depth, None, pose, timestamp_s=index / self.fps)
