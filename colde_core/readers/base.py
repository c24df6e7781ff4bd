"""The one interface every reader gives: a sized, indexable sequence of typed frames."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from colde_core.types import Frame, Intrinsics


class DatasetError(ValueError):
    """A dataset on disk is not what its reader expects; the message names the file."""


class Sequence:
    """Frames of one clip in our conventions (RGB uint8, depth in mm, OpenCV axes, T_world_cam).

    Subclasses set ``name``, ``intrinsics``, ``fps`` and implement ``__len__`` and ``_load``.
    """

    name: str
    intrinsics: Intrinsics
    fps: float
    has_depth: bool = False
    has_normals: bool = False
    has_poses: bool = False
    mask: np.ndarray | None = None
    """The scope's field of view, (H, W) bool (True = image), when the camera gives one."""

    def __len__(self) -> int:
        raise NotImplementedError

    def _load(self, index: int) -> Frame:
        raise NotImplementedError

    def _load_rgb(self, index: int) -> np.ndarray:
        return self._load(index).rgb

    def _checked(self, index: int) -> int:
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"frame index must be an integer, got {type(index).__name__}")
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"{self.name}: frame {index} out of range (0..{n - 1})")
        return int(index)

    def __getitem__(self, index: int) -> Frame:
        return self._load(self._checked(index))

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._load(i)

    def rgb(self, index: int) -> np.ndarray:
        """Only frame ``index``'s image (H, W, 3) uint8 RGB, no ground truth decoded (training
        needs none, and a phantom frame's depth and normals took most of its load time)."""
        return self._load_rgb(self._checked(index))


def read_rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """An 8-bit RGB image (H, W, 3); ``size`` is the expected (width, height)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: not a readable image")
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        raise DatasetError(f"{path}: image is {image.shape[1]} x {image.shape[0]}, expected {size[0]} x {size[1]}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_uint16(path: Path, channels: int, size: tuple[int, int] | None = None) -> np.ndarray:
    """A 16-bit image with the given channel count (RGB order for 3 channels)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: not a readable image")
    if image.dtype != np.uint16:
        raise DatasetError(f"{path}: expected a 16-bit image, got {image.dtype}")
    got = 1 if image.ndim == 2 else image.shape[2]
    if got != channels:
        raise DatasetError(f"{path}: expected {channels} channel(s), got {got}")
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        raise DatasetError(f"{path}: image is {image.shape[1]} x {image.shape[0]}, expected {size[0]} x {size[1]}")
    return image[..., ::-1].copy() if channels == 3 else image


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def numbered_files(folder: Path, pattern: str, index_of, start: int = 0) -> list[Path]:
    """Image files in ``folder`` matching ``pattern``, ordered by their number, which must run
    ``start, start + 1, ...`` without gaps."""
    files = sorted((p for p in folder.glob(pattern) if p.suffix.lower() in IMAGE_SUFFIXES), key=index_of)
    for expected, path in enumerate(files, start):
        got = index_of(path)
        if got != expected:
            raise DatasetError(f"{folder}: frame numbering has a gap: expected frame {expected}, found {path.name}")
    return files
