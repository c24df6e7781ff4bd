"""Frame-to-model pose refinement and tracking-failure detection.

The guess (PoseNet's relative motion chained onto the last pose, or constant velocity) is
refined by aligning the frame's back-projected depth to the model ray-cast at the guessed
pose, so drift is bounded by the map rather than accumulated frame to frame. Alignment is
point-to-plane ICP (default) or Open3D's RGB-D odometry on depth; a result with too little
overlap, too large a residual or an implausible correction is ``lost`` and leaves the map alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from colde_core.geometry import backproject, invert_pose
from colde_core.types import Intrinsics
from fusion.config import TrackerConfig
from fusion.volume import TSDFVolume

TRACKED, LOST = "tracked", "lost"


@dataclass
class TrackResult:
    T_world_cam: np.ndarray
    state: str
    """tracked or lost."""
    refined: bool
    """False when the guess was taken as it is (no model to align to yet, or method none)."""
    overlap: float
    """Share of the frame's points that found the model."""
    residual: float
    """RMS point-to-plane distance of those points (depth units)."""
    reason: str = ""


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


class Tracker:
    def __init__(self, cfg: TrackerConfig, intrinsics: Intrinsics, scale: float) -> None:
        self.cfg, self.scale = cfg, scale
        w = max(16, int(round(intrinsics.width * cfg.render_scale)))
        h = max(16, int(round(intrinsics.height * cfg.render_scale)))
        self.small = intrinsics.scaled(w, h)
        self.K = intrinsics.K

    def _small(self, depth: np.ndarray) -> np.ndarray:
        return cv2.resize(depth, (self.small.width, self.small.height), interpolation=cv2.INTER_NEAREST)

    def track(self, depth: np.ndarray, T_guess: np.ndarray, volume: TSDFVolume) -> TrackResult:
        """Refine ``T_guess`` (T_world_cam) for a frame with ``depth`` (H, W) against ``volume``."""
        if self.cfg.method == "none":
            return TrackResult(T_guess, TRACKED, False, 1.0, 0.0)
        small = self._small(depth)
        blocks = volume.frustum_blocks(small, self.small.K, T_guess)
        model = volume.render(self.small.K, self.small.width, self.small.height, T_guess, blocks)
        have = model.depth > 0
        if have.mean() < self.cfg.min_model_pixels:
            return TrackResult(T_guess, TRACKED, False, 0.0, 0.0, "model does not cover the view yet")
        valid = (small > volume.depth_min) & (small < volume.depth_max)
        if valid.sum() < 50:
            return TrackResult(T_guess, LOST, False, 0.0, 0.0, "too few valid depth pixels")
        if self.cfg.method == "icp":
            T, overlap, residual = self._icp(small, valid, model, T_guess)
        else:
            T, overlap, residual = self._odometry(small, model.depth, T_guess)
        jump = invert_pose(T_guess) @ T
        moved, turned = float(np.linalg.norm(jump[:3, 3])), rotation_deg(jump[:3, :3])
        reason = ""
        if overlap < self.cfg.min_overlap:
            reason = f"overlap {overlap:.2f} < {self.cfg.min_overlap}"
        elif residual > self.cfg.max_residual_rel * self.scale:
            reason = f"residual {residual / self.scale:.3f} x scale > {self.cfg.max_residual_rel}"
        elif moved > self.cfg.max_jump_rel * self.scale or turned > self.cfg.max_jump_deg:
            reason = f"implausible correction ({moved / self.scale:.2f} x scale, {turned:.1f} deg)"
        return TrackResult(T if not reason else T_guess, LOST if reason else TRACKED, True, overlap, residual, reason)

    def _icp(self, small, valid, model, T_guess):
        points = backproject(small, self.small.K)[valid].astype(np.float32)
        target_ok = model.depth > 0
        source = o3d.t.geometry.PointCloud(o3c.Tensor(points))
        target = o3d.t.geometry.PointCloud(o3c.Tensor(np.ascontiguousarray(model.points_world[target_ok])))
        target.point.normals = o3c.Tensor(np.ascontiguousarray(model.normals_world[target_ok]))
        reg = o3d.t.pipelines.registration
        result = reg.icp(
            source, target, self.cfg.max_correspondence_rel * self.scale, o3c.Tensor(T_guess),
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=self.cfg.iterations),
        )
        return result.transformation.numpy().astype(np.float64), float(result.fitness), float(result.inlier_rmse)

    def _odometry(self, small, model_depth, T_guess):
        odo = o3d.t.pipelines.odometry
        src = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(np.zeros((*small.shape, 3), np.float32))), o3d.t.geometry.Image(o3c.Tensor(small.astype(np.float32))))
        tgt = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(np.zeros((*small.shape, 3), np.float32))), o3d.t.geometry.Image(o3c.Tensor(model_depth.astype(np.float32))))
        result = odo.rgbd_odometry_multi_scale(
            src, tgt, o3c.Tensor(self.small.K), o3c.Tensor(np.eye(4)), 1.0, float(self.scale * 10),
            [odo.OdometryConvergenceCriteria(10), odo.OdometryConvergenceCriteria(5)], odo.Method.PointToPlane,
            odo.OdometryLossParams(depth_outlier_trunc=self.cfg.max_correspondence_rel * self.scale),
        )
        T_guess_cam = result.transformation.numpy().astype(np.float64)  # source (this frame) -> target (guess view)
        return T_guess @ T_guess_cam, float(result.fitness), float(result.inlier_rmse)
