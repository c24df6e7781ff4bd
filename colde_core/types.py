"""Typed values that cross component boundaries.

Conventions (docs/api.md): OpenCV camera axes (x right, y down, z forward),
the centre of pixel (u, v) at image coordinates (u, v), poses are camera-to-world
``T_world_cam`` 4x4 matrices, lengths in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DISTORTION_MODELS = ("opencv", "fisheye")


@dataclass(frozen=True)
class Distortion:
    """A lens distortion model as OpenCV understands it."""

    model: str
    """``"opencv"`` (k1 k2 p1 p2 [k3 ...]) or ``"fisheye"`` (k1 k2 k3 k4)."""
    coeffs: tuple[float, ...]
    """The coefficients in OpenCV's order."""

    def __post_init__(self) -> None:
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"distortion model {self.model!r} is not one of {DISTORTION_MODELS}")
        if self.model == "fisheye" and len(self.coeffs) != 4:
            raise ValueError(f"fisheye distortion needs 4 coefficients, got {len(self.coeffs)}")
        if self.model == "opencv" and len(self.coeffs) not in (4, 5, 8, 12, 14):
            raise ValueError(f"opencv distortion needs 4, 5, 8, 12 or 14 coefficients, got {len(self.coeffs)}")

    def to_json(self) -> dict:
        return {"model": self.model, "coeffs": list(self.coeffs)}

    @classmethod
    def from_json(cls, value: dict | None) -> Distortion | None:
        if value is None:
            return None
        if not isinstance(value, dict) or "model" not in value or "coeffs" not in value:
            raise ValueError("distortion must be null or {'model': ..., 'coeffs': [...]}")
        return cls(str(value["model"]), tuple(float(c) for c in value["coeffs"]))


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: image size and K, optionally with lens distortion."""

    width: int
    height: int
    K: np.ndarray = field(repr=False)
    """(3, 3) float64, OpenCV's K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
    distortion: Distortion | None = None

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[0, 1] != 0:
            raise ValueError(f"K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width} x {self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """A centred pinhole camera with square pixels and the given horizontal field of view."""
        f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(width, height, K)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """K for the same camera resized to ``width`` x ``height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Intrinsics(width, height, K, self.distortion)


@dataclass
class Frame:
    """One video frame in our conventions, with whatever ground truth is known."""

    index: int
    rgb: np.ndarray = field(repr=False)
    """(H, W, 3) uint8, RGB."""
    depth_mm: np.ndarray | None = field(default=None, repr=False)
    """(H, W) float32 depth along the camera z axis in mm; 0 where unknown."""
    normals: np.ndarray | None = field(default=None, repr=False)
    """(H, W, 3) float32 unit normals in the camera frame; 0 where unknown."""
    T_world_cam: np.ndarray | None = field(default=None, repr=False)
    """(4, 4) float64 camera-to-world pose, mm."""
    timestamp_s: float | None = None
