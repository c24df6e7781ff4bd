"""Readers for footage without ground truth: a video file (OpenCV) or a folder of images.

Neither carries a calibration: pass a ``camera.json`` (the colde-seq camera fields), or the
camera is guessed as a centred pinhole with a 110-degree horizontal field of view and
``intrinsics_guessed`` is set so callers can say so.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from colde_core.camera import mask_pixels
from colde_core.readers.base import IMAGE_SUFFIXES, DatasetError, Sequence, read_rgb
from colde_core.types import Frame, Intrinsics

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".m4v", ".webm", ".wmv")
DEFAULT_HFOV_DEG = 110.0


def _camera(
    camera: str | Path | Intrinsics | None, width: int, height: int, source: Path
) -> tuple[Intrinsics, bool, np.ndarray | None]:
    """(intrinsics, guessed, field-of-view mask or None)."""
    if camera is None:
        return Intrinsics.from_fov(width, height, DEFAULT_HFOV_DEG), True, None
    mask = None
    if isinstance(camera, Intrinsics):
        intrinsics = camera
    else:
        from colde_core.readers.colde_seq import read_camera_json

        intrinsics, meta = read_camera_json(Path(camera))
        mask = mask_pixels(meta.get("mask"), intrinsics.width, intrinsics.height)
    if (intrinsics.width, intrinsics.height) != (width, height):
        raise DatasetError(
            f"{source}: frames are {width} x {height} but the camera says {intrinsics.width} x {intrinsics.height}"
        )
    return intrinsics, False, mask


class VideoSequence(Sequence):
    """A video file decoded with OpenCV; sequential iteration is the fast path."""

    def __init__(
        self, path: str | Path, camera: str | Path | Intrinsics | None = None, fps: float | None = None
    ) -> None:
        self.path = Path(path)
        self.name = self.path.stem
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: no such video file")
        cap = self._open()
        try:
            ok, first = cap.read()
            if not ok:
                raise DatasetError(f"{self.path}: no frame could be decoded")
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.fps = float(fps or cap.get(cv2.CAP_PROP_FPS) or 30.0)
        finally:
            cap.release()
        self._count = count if count > 0 else sum(1 for _ in self._frames())
        self.intrinsics, self.intrinsics_guessed, self.mask = _camera(camera, first.shape[1], first.shape[0], self.path)

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise DatasetError(f"{self.path}: OpenCV cannot open this video")
        return cap

    def _frames(self, start: int = 0) -> Iterator:
        cap = self._open()
        try:
            if start:
                cap.set(cv2.CAP_PROP_POS_FRAMES, start)
            while True:
                ok, bgr = cap.read()
                if not ok:
                    return
                yield bgr
        finally:
            cap.release()

    def __len__(self) -> int:
        return self._count

    def _frame(self, index: int, bgr) -> Frame:
        return Frame(index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), timestamp_s=index / self.fps)

    def _load(self, index: int) -> Frame:
        for bgr in self._frames(index):
            return self._frame(index, bgr)
        raise DatasetError(f"{self.path}: frame {index} could not be decoded")

    def __iter__(self) -> Iterator[Frame]:
        for index, bgr in enumerate(self._frames()):
            if index >= self._count:
                return
            yield self._frame(index, bgr)


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


class ImageFolderSequence(Sequence):
    """Every image in a folder, in natural name order (frame2 before frame10)."""

    def __init__(self, root: str | Path, camera: str | Path | Intrinsics | None = None, fps: float = 30.0) -> None:
        self.root = Path(root)
        self.name = self.root.name
        self.fps = fps
        self.files = sorted((p for p in self.root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if not self.files:
            raise DatasetError(f"{self.root}: no images ({', '.join(IMAGE_SUFFIXES)})")
        first = read_rgb(self.files[0])
        self.size = (first.shape[1], first.shape[0])
        self.intrinsics, self.intrinsics_guessed, self.mask = _camera(camera, *self.size, self.root)

    def __len__(self) -> int:
        return len(self.files)

    def _load(self, index: int) -> Frame:
        return Frame(index, read_rgb(self.files[index], self.size), timestamp_s=index / self.fps)
