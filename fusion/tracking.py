"""Frame-to-model pose refinement and tracking-failure detection.

The guess (PoseNet's relative motion chained onto the last pose, or constant velocity) is
refined by aligning the frame's back-projected depth to the model ray-cast at the guessed
pose, so drift is bounded by the map rather than accumulated frame to frame. Alignment is
point-to-plane ICP (default) or Open3D's RGB-D odometry on depth; a result with too little
overlap, too large a residual or an implausible correction is ``lost`` and leaves the map alone.
"""

from __future__ import annotations

from dataclasses import dataclass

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


def volume_voxel(scale: float) -> float:
    return 0.025 * scale


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


class Tracker:
    def __init__(self, cfg: TrackerConfig, intrinsics: Intrinsics, scale: float) -> None:
        self.cfg, self.scale = cfg, scale
        n = cfg.stride
        # Every n-th pixel: pixel (u, v) of the decimated image is pixel (n u, n v) of the frame,
        # so its K is K / n exactly (a resize would shift it by a fraction of a pixel, which
        # biased the alignment by half a millimetre in our phantom tests).
        K = intrinsics.K.copy()
        K[:2] /= n
        h, w = len(range(0, intrinsics.height, n)), len(range(0, intrinsics.width, n))
        self.small = Intrinsics(w, h, K)
        self.K = intrinsics.K

    def _small(self, image: np.ndarray) -> np.ndarray:
        n = self.cfg.stride
        return np.ascontiguousarray(image[::n, ::n])

    def track(self, depth: np.ndarray, rgb: np.ndarray, T_guess: np.ndarray, volume: TSDFVolume, young: bool = False) -> TrackResult:
        """Refine ``T_guess`` (T_world_cam) for a frame (depth (H, W), rgb (H, W, 3) uint8) against ``volume``.

        ``young``: the segment has only just started, so a view the model does not cover yet
        is expected and the guess is taken; later, it means the camera left the map (lost)."""
        if self.cfg.method == "none":
            return TrackResult(T_guess, TRACKED, False, 1.0, 0.0)
        small = self._small(depth)
        small_rgb = self._small(rgb).astype(np.float32) / 255.0
        blocks = volume.frustum_blocks(small, self.small.K, T_guess)
        model = volume.render(self.small.K, self.small.width, self.small.height, T_guess, blocks)
        have = model.depth > 0
        if have.mean() < self.cfg.min_model_pixels:
            if young:
                return TrackResult(T_guess, TRACKED, False, 0.0, 0.0, "model does not cover the view yet")
            return TrackResult(T_guess, LOST, False, float(have.mean()), 0.0, "the view is off the map")
        valid = (small > volume.depth_min) & (small < volume.depth_max)
        if valid.sum() < 50:
            return TrackResult(T_guess, LOST, False, 0.0, 0.0, "too few valid depth pixels")
        if self.cfg.method in ("icp", "colored_icp"):
            T, overlap, residual = self._icp(small, small_rgb, valid, model, T_guess, colored=self.cfg.method == "colored_icp")
        else:
            T, overlap, residual = self._odometry(small, small_rgb, model, T_guess)
        if not np.isfinite(T).all():
            return TrackResult(T_guess, LOST, True, overlap, residual, "alignment diverged (non-finite pose)")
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

    def _icp(self, small, small_rgb, valid, model, T_guess, colored: bool):
        points = backproject(small, self.small.K)[valid].astype(np.float32)
        target_ok = (model.depth > 0) & np.isfinite(model.normals_world).all(-1)
        source = o3d.t.geometry.PointCloud(o3c.Tensor(points))
        target = o3d.t.geometry.PointCloud(o3c.Tensor(np.ascontiguousarray(model.points_world[target_ok])))
        target.point.normals = o3c.Tensor(np.ascontiguousarray(model.normals_world[target_ok]))
        reg = o3d.t.pipelines.registration
        if colored:
            source.point.colors = o3c.Tensor(np.ascontiguousarray(small_rgb[valid]))
            target.point.colors = o3c.Tensor(np.ascontiguousarray(model.color[target_ok].astype(np.float32)))
            source.estimate_normals(max_nn=16, radius=3 * volume_voxel(self.scale))
        estimation = reg.TransformationEstimationForColoredICP() if colored else reg.TransformationEstimationPointToPlane()
        result = reg.icp(
            source, target, self.cfg.max_correspondence_rel * self.scale, o3c.Tensor(T_guess),
            estimation,
            reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=self.cfg.iterations),
        )
        return result.transformation.numpy().astype(np.float64), float(result.fitness), float(result.inlier_rmse)

    def _odometry(self, small, small_rgb, model, T_guess):
        odo = o3d.t.pipelines.odometry
        src = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(small_rgb))), o3d.t.geometry.Image(o3c.Tensor(small.astype(np.float32))))
        tgt = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(model.color.astype(np.float32)))), o3d.t.geometry.Image(o3c.Tensor(model.depth.astype(np.float32))))
        result = odo.rgbd_odometry_multi_scale(
            src, tgt, o3c.Tensor(self.small.K), o3c.Tensor(np.eye(4)), 1.0, float(self.scale * 10),
            [odo.OdometryConvergenceCriteria(20), odo.OdometryConvergenceCriteria(10)], getattr(odo.Method, self.cfg.odometry_loss),
            odo.OdometryLossParams(depth_outlier_trunc=self.cfg.max_correspondence_rel * self.scale),
        )
        T_guess_cam = result.transformation.numpy().astype(np.float64)  # source (this frame) -> target (guess view)
        return T_guess @ T_guess_cam, float(result.fitness), float(result.inlier_rmse)
