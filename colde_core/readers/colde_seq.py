"""Reader for the ``colde-seq`` version 1 folder (docs/api.md section 1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colde_core import camera, tum
from colde_core.readers.base import (
    DatasetError,
    Sequence,
    numbered_files,
    read_rgb,
    read_uint16,
)
from colde_core.seqio import decode_depth, decode_normals
from colde_core.types import Frame, Intrinsics


def _frame_number(path: Path) -> int:
    try:
        return int(path.stem)
    except ValueError:
        raise DatasetError(f"{path}: frame files must be named by their number, like 000000.png") from None


def read_camera_json(path: Path) -> tuple[Intrinsics, dict]:
    """Intrinsics and the raw dict from a ``camera.json`` (``colde_core.camera``); errors name the file and field."""
    try:
        return camera.read_camera_json(path)
    except ValueError as e:
        raise DatasetError(str(e)) from None


class ColdeSequence(Sequence):
    """A ``colde-seq`` folder; ground truth is loaded when its files are present."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: not a folder")
        self.name = self.root.name
        self.intrinsics, self.meta = read_camera_json(self.root / "camera.json")
        self.mask = camera.mask_pixels(self.meta.get("mask"), self.intrinsics.width, self.intrinsics.height)
        self.fps = float(self.meta.get("fps", 20.0))
        self.survey_max_depth_mm = self.meta.get("survey_max_depth_mm")
        rgb_dir = self.root / "rgb"
        if not rgb_dir.is_dir():
            raise DatasetError(f"{rgb_dir}: missing (every colde-seq folder needs rgb/)")
        self.rgb_files = numbered_files(rgb_dir, "*", _frame_number)
        if not self.rgb_files:
            raise DatasetError(f"{rgb_dir}: no frames (expected 000000.png ...)")
        read_rgb(self.rgb_files[0], self._size)  # fail early on a size that disagrees
        self.depth_files = self._ground_truth_files("depth")
        self.normal_files = self._ground_truth_files("normals")
        self.has_depth, self.has_normals = self.depth_files is not None, self.normal_files is not None
        self.poses = None
        poses_path = self.root / "poses.txt"
        if poses_path.is_file():
            try:
                indices, poses = tum.read(poses_path)
            except ValueError as e:
                raise DatasetError(str(e)) from None
            if len(poses) != len(self) or not np.array_equal(indices, np.arange(len(self))):
                raise DatasetError(
                    f"{poses_path}: has {len(poses)} poses for {len(self)} frames; "
                    f"expected one per frame, indices 0..{len(self) - 1}"
                )
            self.poses = poses
        self.has_poses = self.poses is not None
        self.mesh_path = self.root / "mesh.ply" if (self.root / "mesh.ply").is_file() else None
        self.surveyed_path = self.root / "surveyed.npy" if (self.root / "surveyed.npy").is_file() else None

    @property
    def _size(self) -> tuple[int, int]:
        return self.intrinsics.width, self.intrinsics.height

    def _ground_truth_files(self, sub: str) -> list[Path] | None:
        folder = self.root / sub
        if not folder.is_dir() or not any(folder.iterdir()):
            return None
        files = numbered_files(folder, "*.png", _frame_number)
        if len(files) != len(self.rgb_files):
            raise DatasetError(f"{folder}: has {len(files)} files for {len(self.rgb_files)} frames in rgb/")
        return files

    def __len__(self) -> int:
        return len(self.rgb_files)

    def _load_rgb(self, index: int) -> np.ndarray:
        return read_rgb(self.rgb_files[index], self._size)

    def _load(self, index: int) -> Frame:
        rgb = self._load_rgb(index)
        depth = decode_depth(read_uint16(self.depth_files[index], 1, self._size)) if self.depth_files else None
        normals = decode_normals(read_uint16(self.normal_files[index], 3, self._size)) if self.normal_files else None
        pose = self.poses[index] if self.poses is not None else None
        return Frame(index, rgb, depth, normals, pose, timestamp_s=index / self.fps)
