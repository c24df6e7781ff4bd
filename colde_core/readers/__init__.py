"""Dataset readers. Each yields the same typed frames in our conventions (mm, OpenCV axes,
``T_world_cam``); ``open_sequence`` picks the reader from what it finds on disk."""

from __future__ import annotations

from pathlib import Path

from colde_core.readers.base import DatasetError, Sequence
from colde_core.readers.c3vd import C3VDSequence
from colde_core.readers.colde_seq import ColdeSequence
from colde_core.readers.simcol3d import SimCol3DSequence
from colde_core.readers.video import VIDEO_SUFFIXES, ImageFolderSequence, VideoSequence

__all__ = [
    "C3VDSequence",
    "ColdeSequence",
    "DatasetError",
    "ImageFolderSequence",
    "Sequence",
    "SimCol3DSequence",
    "VideoSequence",
    "open_sequence",
]


def open_sequence(path: str | Path, camera: str | Path | None = None) -> Sequence:
    """Open a colde-seq folder, a C3VD or SimCol3D sequence, a video file or an image folder.

    ``camera`` (a camera.json) calibrates videos and image folders; C3VD takes its cam.txt.
    """
    p = Path(path)
    if p.is_file():
        if p.suffix.lower() in VIDEO_SUFFIXES:
            return VideoSequence(p, camera)
        raise DatasetError(f"{p}: not a video file ({', '.join(VIDEO_SUFFIXES)}) or a sequence folder")
    if not p.is_dir():
        raise DatasetError(f"{p}: no such file or folder")
    if (p / "camera.json").exists() or (p / "rgb").is_dir():
        return ColdeSequence(p)
    if any(p.glob("*_color.*")):
        return C3VDSequence(p, calibration=camera)
    if any(p.glob("FrameBuffer_*")):
        return SimCol3DSequence(p)
    return ImageFolderSequence(p, camera)
