"""How a frame's depth becomes the map's units, in one object with a public face.

- ``power``, ``reference``: a model's depth compression undone, ``reference (d / reference) ^
  power`` (the power from the config, else the model's model.json ``depth_power``, else 1; the
  reference is the model's ``depth_median``, so its usual depth stays where it was).
- ``scale``: the map's unit, the length every ``*_rel`` setting is a multiple of: the config's
  ``depth_scale``, else the model's typical ``depth_median`` checked against the first fused
  frame (kept within a factor 2 of its median), else the first frame's median depth.
- ``mm_per_unit``: with ground-truth poses, network depth in mm by one factor for the session
  (the first frame's median ratio to its truth, the scale a Sim(3) alignment would fix), or a
  factor per frame (``gt_scale = "frame"``, the oracle of ``benchmarks/depth_ceiling.py``).
"""

from __future__ import annotations

import numpy as np

from colde_core.types import Frame
from fusion.config import ReconConfig


class DepthScaleError(ValueError):
    """A frame whose depth cannot be put in the map's units (reported for that frame)."""


class DepthScale:
    def __init__(self, cfg: ReconConfig, model=None) -> None:
        self.cfg = cfg
        self.power, self.reference = 1.0, 1.0
        network = cfg.depth_source == "model" and model is not None
        if network:
            meta = model.meta
            self.reference = float(meta.get("depth_median") or 1.0)
            power = cfg.depth_power if cfg.depth_power is not None else meta.get("depth_power", 1.0)
            if isinstance(power, bool) or not isinstance(power, (int, float)) or not power > 0:
                raise ValueError(f"{model.path}/model.json: depth_power must be a positive number, got {power!r}")
            self.power = float(power)
        self.scale: float | None = cfg.depth_scale
        typical = model.meta.get("depth_median") if network else None
        self.provisional = self.scale is None and bool(typical)
        """True while ``scale`` is the model's typical depth, not yet checked against a frame."""
        if self.provisional:
            self.scale = float(typical)
        self.mm_per_unit: float | None = None

    def network(self, depth: np.ndarray, frame: Frame, truth: np.ndarray | None = None) -> np.ndarray:
        """The network's depth with the power applied and, with ground-truth poses, in mm.
        ``truth``: the frame's true depth as the network saw it (undistorted like the image);
        default the frame's own."""
        if self.power != 1.0:
            m = self.reference
            depth = (m * (depth / m) ** self.power).astype(np.float32)
        if self.cfg.pose_source == "gt":
            depth = depth * self.to_mm(frame, depth, truth)
        return depth

    def to_mm(self, frame: Frame, depth: np.ndarray, truth: np.ndarray | None = None) -> float:
        """The factor that puts the network's depth in the phantom's mm (see the module's text)."""
        if self.mm_per_unit is None or self.cfg.gt_scale == "frame":
            gt = (
                truth
                if truth is not None
                else None
                if frame.depth_mm is None
                else np.asarray(frame.depth_mm, np.float32)
            )
            ok = (
                None
                if gt is None or gt.shape != depth.shape
                else (gt > 0) & np.isfinite(gt) & (depth > 0) & np.isfinite(depth)
            )
            if ok is None or not ok.any():
                raise DepthScaleError(
                    "pose_source gt with network depth: the first frame needs ground-truth "
                    "depth to put the network's relative depth in mm"
                )
            self.mm_per_unit = float(np.median(gt[ok]) / np.median(depth[ok]))
        return self.mm_per_unit

    def settle(self, depth: np.ndarray) -> float:
        """At a fused frame: the map's unit, decided by this frame if it is not yet."""
        if self.scale is None or self.provisional:
            median = float(np.median(depth[depth > 0]))
            if self.scale is None or not 0.5 <= median / self.scale <= 2.0:
                self.scale = median  # not the model's usual range: the frame decides
            self.provisional = False
        return self.scale

    def restore(self, scale: float) -> None:
        self.scale, self.provisional = scale, False
