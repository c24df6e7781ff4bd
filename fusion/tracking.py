"""Pose refinement and tracking-failure detection.

The guess (PoseNet's relative motion chained onto the last pose, or no motion) is refined
against a target, by Open3D's RGB-D odometry (``tracker.aligner`` odometry, the default) or by
point-to-plane ICP of the frame's back-projected depth (``icp``):

- ``keyframe`` (ground-truth depth, ICP): the last keyframe's own depth. A new keyframe is taken
  when the overlap or the distance from it says the view has moved on, so error grows per
  keyframe, not per frame.
- ``frame`` (network depth, odometry): the previous keyframe's depth and image, after this
  frame's depth is scaled to it (median ratio where the previous frame's points land); the
  network's depth scale wobbles from frame to frame, and a rigid alignment cannot absorb that.
  The scaled depth is what gets integrated, so the map keeps one scale.
- ``model_icp`` / ``model_odometry``: the TSDF ray-cast at the guessed pose (ICP, or Open3D's
  projective RGB-D odometry). On our phantom the ray-cast surface sits about a quarter voxel
  off the true wall along the view rays, and aligning to it walked the camera away by about
  half a millimetre a frame; see docs/reconstruction.md for the comparison.
- ``none``: the guess as it is.

A result with too little overlap, too large a residual or an implausible correction is
``lost``: the caller leaves the map alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from colde_core.geometry import backproject, invert_pose, project
from colde_core.types import Intrinsics
from fusion.config import TrackerConfig
from fusion.volume import TSDFVolume

TRACKED, LOST = "tracked", "lost"
TRACKING_WIDTH = 72
"""Points across the decimated image that tracking aligns (``TrackerConfig.stride`` None): every
4th pixel of the 288-pixel-wide frames the tracker was tuned on."""
ODOMETRY_WIDTH = 144
"""... and across the images that the frame tracker's RGB-D odometry aligns (``aligner``
odometry): every 2nd pixel at 288 (on the six val/tune colons with v5's depth: 1.586 mm / 57.4%
against 1.991 / 51.4% at every 4th)."""
REG = o3d.t.pipelines.registration


@dataclass
class TrackResult:
    T_world_cam: np.ndarray
    state: str
    """tracked or lost."""
    refined: bool
    """False when the guess was taken as it is (nothing to align to yet, or method none)."""
    overlap: float
    """Share of the frame's points that found the target."""
    residual: float
    """RMS distance of those points (depth units)."""
    reason: str = ""
    depth_gain: float = 1.0
    """``frame`` method: the factor the frame's depth was multiplied by to match the previous
    frame's; the caller integrates the depth times this."""
    anchored: bool = False
    """``frame`` method: placed against an anchor of the map (a revisit or a relocalisation): the
    frames after it align to it, so that the pose and depth scale it took carry on."""


@dataclass
class Keyframe:
    T_world_cam: np.ndarray
    cloud: o3d.geometry.PointCloud | None
    """Camera frame, with normals (and colours): Open3D's legacy cloud, whose ICP is about twice as fast as the tensor
    API's at these sizes (a few thousand points) on the CPU. History: 2026-12-21-settings-history.md."""
    points: np.ndarray
    """The same points, (n, 3) float32."""
    rgb: np.ndarray | None = None  # the frame (frame method: its photometric check)
    depth: np.ndarray | None = None  # the decimated depth (frame method, ``aligner`` odometry)
    normals: np.ndarray | None = None  # image-neighbour normals of the points (``pca_normals`` off)
    colors: np.ndarray | None = None  # the points' colours, uint8 (``photometric``)
    rgbd: o3d.t.geometry.RGBDImage | None = None
    """Its image and depth as the odometry reads them, built on first use: every frame aligned to
    it, in every gain pass, reads the same one."""


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def depth_normals(points: np.ndarray) -> np.ndarray:
    """Normals (h, w, 3) of an organised point map (h, w, 3) from neighbour cross products."""
    dx = np.zeros_like(points)
    dy = np.zeros_like(points)
    dx[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dy[1:-1] = points[2:] - points[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), 0).astype(np.float32)


def depth_gain(points: np.ndarray, T_cam_key: np.ndarray, depth: np.ndarray, K: np.ndarray) -> float:
    """The median ratio of another view's points (n, 3), moved into this camera by ``T_cam_key``,
    to this camera's depth (h, w) where they land: the factor that brings the depth to their
    scale. 1 when fewer than 50 land within 30% of it."""
    uv, z = project(points @ T_cam_key[:3, :3].T + T_cam_key[:3, 3], K)
    # bilinear, not the nearest pixel: on exact depth and poses the nearest pixel read the
    # previous frame's points 0.6% too far on average, and the kept scale crept up with it
    # cv2.remap takes maps under 32767 rows: the points as rows of 1024 (padded off the image)
    n = len(uv)
    maps = np.full((2, -(-n // 1024) * 1024), -1.0, np.float32)
    maps[:, :n] = uv.T
    here = cv2.remap(
        depth.astype(np.float32),
        maps[0].reshape(-1, 1024),
        maps[1].reshape(-1, 1024),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    ).ravel()[:n]
    ok = (here > 0) & (z > 0)
    ratio = z[ok] / here[ok]
    ratio = ratio[np.abs(np.log(ratio)) < 0.3]
    return float(np.median(ratio)) if len(ratio) >= 50 else 1.0


class Tracker:
    """What every tracking method shares: the decimated camera, the plausibility and
    alignment checks, the photometric residual and the aligners. One subclass a method
    (``TRACKER_CLASSES``, built by ``make_tracker``); the Reconstruction calls ``track`` for each
    frame, ``accept`` after integrating it and ``reset`` at a new map segment."""

    method = ""

    def __init__(self, cfg: TrackerConfig, intrinsics: Intrinsics, scale: float, view: float = 1.0) -> None:
        """``view``: the share of the frame inside the field of view (the stride keeps enough
        points there, ``tracking_stride``)."""
        self.cfg, self.scale = cfg, scale
        columns = ODOMETRY_WIDTH if cfg.method == "frame" and cfg.aligner == "odometry" else TRACKING_WIDTH
        n = self.stride = cfg.stride or tracking_stride(intrinsics.width, intrinsics.height, view, columns)
        # Every n-th pixel: pixel (u, v) of the decimated image is pixel (n u, n v) of the frame,
        # so its K is K / n exactly (a resize would shift it by a fraction of a pixel).
        K = intrinsics.K.copy()
        K[:2] /= n
        h, w = len(range(0, intrinsics.height, n)), len(range(0, intrinsics.width, n))
        self.small = Intrinsics(w, h, K)
        self.keyframe: Keyframe | None = None

    def small_image(self, image: np.ndarray) -> np.ndarray:
        n = self.stride
        return np.ascontiguousarray(image[::n, ::n])

    def points(self, depth: np.ndarray, volume: TSDFVolume) -> tuple[np.ndarray, np.ndarray]:
        """The decimated depth back-projected (h, w, 3) and where it lies in the volume's range."""
        small = self.small_image(depth)
        valid = (small > volume.depth_min) & (small < volume.depth_max)
        return backproject(small, self.small.K).astype(np.float32), valid

    # -- the interface ---------------------------------------------------------------------------
    def track(
        self,
        depth: np.ndarray,
        rgb: np.ndarray,
        T_guess: np.ndarray,
        volume: TSDFVolume,
        young: bool = False,
        T_prev: np.ndarray | None = None,
        prev_rgb: np.ndarray | None = None,
        T_cur_prev: np.ndarray | None = None,
    ) -> TrackResult:
        """Refine ``T_guess`` (T_world_cam) for a frame (depth (H, W), rgb (H, W, 3) uint8).

        ``young``: the segment has only just started, so a view the model does not cover yet
        is expected and the guess is taken; later, it means the camera left the map (lost)."""
        points, valid = self.points(depth, volume)
        if valid.sum() < 50:
            return TrackResult(T_guess, LOST, False, 0.0, 0.0, "too few valid depth pixels")
        return self.refine(depth, rgb, points, valid, T_guess, volume, young, T_prev)

    def refine(self, depth, rgb, points, valid, T_guess, volume, young, T_prev) -> TrackResult:
        raise NotImplementedError

    def accept(
        self, depth: np.ndarray, rgb: np.ndarray, T_world_cam: np.ndarray, result: TrackResult, volume: TSDFVolume
    ) -> None:
        """After a frame was tracked (and integrated); methods with keyframes take one here."""

    def gap(self) -> None:
        """Frames were passed over (skipped by the quality check, or lost): methods that keep an
        older keyframe than the last tracked frame take that frame instead."""

    def reset(self) -> None:
        self.keyframe = None

    # -- checks shared by the methods ------------------------------------------------------------
    def photometric_residual(
        self, depth: np.ndarray, rgb: np.ndarray, prev_rgb: np.ndarray, T_cur_prev: np.ndarray
    ) -> float:
        """Mean |grey difference| (0..1) between this frame and the previous one warped into it
        by this frame's depth and the motion (the self-supervised signal, every n-th pixel)."""
        d = self.small_image(depth)
        P = backproject(d, self.small.K).reshape(-1, 3)
        T_prev_cur = invert_pose(T_cur_prev)
        Q = P @ T_prev_cur[:3, :3].T + T_prev_cur[:3, 3]
        z = Q[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (self.small.K[0, 0] * Q[:, 0] / z + self.small.K[0, 2]).astype(np.float32).reshape(d.shape)
            v = (self.small.K[1, 1] * Q[:, 1] / z + self.small.K[1, 2]).astype(np.float32).reshape(d.shape)
        grey_prev = cv2.cvtColor(self.small_image(prev_rgb), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
        grey = cv2.cvtColor(self.small_image(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
        warped = cv2.remap(grey_prev, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        ok = (warped >= 0) & (z.reshape(d.shape) > 0) & (d > 0)
        if ok.mean() < 0.2:
            return 1.0
        if self.cfg.odometry_gain:  # the same brightness on both sides (a light whose gain swings)
            a, b = float(np.median(warped[ok])), float(np.median(grey[ok]))
            if a > 1e-3 and b > 1e-3:
                return float(np.mean(np.abs(warped[ok] * (0.5 / a) - grey[ok] * (0.5 / b))))
        return float(np.mean(np.abs(warped[ok] - grey[ok])))

    def _plausible(self, T_guess: np.ndarray, T_prev: np.ndarray | None) -> TrackResult:
        """No refinement: the guess stands unless the motion from the last pose is implausible."""
        if T_prev is not None:
            step = invert_pose(T_prev) @ T_guess
            moved, turned = float(np.linalg.norm(step[:3, 3])), rotation_deg(step[:3, :3])
            if moved > self.cfg.max_jump_rel * self.scale or turned > self.cfg.max_jump_deg:
                return TrackResult(
                    T_guess,
                    LOST,
                    False,
                    0.0,
                    0.0,
                    f"implausible motion ({moved / self.scale:.2f} x scale, {turned:.1f} deg in one frame)",
                )
        return TrackResult(T_guess, TRACKED, False, 1.0, 0.0)

    def _judge(self, T, T_guess, overlap, residual) -> TrackResult:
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

    def _surface(self, points: np.ndarray, valid: np.ndarray, small_rgb: np.ndarray):
        """(points (n, 3), their normals or None with ``pca_normals``, their colours or None) of an
        organised point map where ``valid``, leaving out the points without image-neighbour normals."""
        ok, normals = valid, None
        if not self.cfg.pca_normals:
            normals = depth_normals(points)
            ok = valid & (np.abs(normals).sum(-1) > 0)
            normals = normals[ok]
        colors = small_rgb[ok] if self.cfg.photometric else None
        return np.ascontiguousarray(points[ok]), normals, colors

    def _make_keyframe(self, depth: np.ndarray, rgb: np.ndarray, T_world_cam: np.ndarray, volume: TSDFVolume) -> None:
        points, valid = self.points(depth, volume)
        points, normals, colors = self._surface(points, valid, self.small_image(rgb))
        small_depth = np.where(valid, self.small_image(depth), 0).astype(np.float32)
        self.keyframe = Keyframe(T_world_cam, None, points, rgb, small_depth, normals, colors)
        if not (self.method == "frame" and self.cfg.aligner == "odometry"):
            self.cloud(self.keyframe)  # ICP aligns to it every frame: built now

    def cloud(self, key: Keyframe) -> o3d.geometry.PointCloud:
        """The keyframe's cloud with normals (and colours) for ICP, built on first use."""
        if key.cloud is None:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(key.points.astype(np.float64)))
            if key.normals is None:
                cloud.estimate_normals(
                    o3d.geometry.KDTreeSearchParamHybrid(
                        radius=2 * self.cfg.max_correspondence_rel * self.scale, max_nn=16
                    )
                )
            else:
                cloud.normals = o3d.utility.Vector3dVector(key.normals.astype(np.float64))
            if key.colors is not None:  # coloured ICP computes the colour gradients of its target itself
                cloud.colors = o3d.utility.Vector3dVector(key.colors.astype(np.float64) / 255)
            key.cloud = cloud
        return key.cloud

    # -- aligners ---------------------------------------------------------------------------------
    def _icp(self, points: np.ndarray, target, init: np.ndarray, colors: np.ndarray | None = None):
        if isinstance(target, o3d.geometry.PointCloud):
            return self._icp_legacy(points, target, init, colors)
        source = o3d.t.geometry.PointCloud(o3c.Tensor(np.ascontiguousarray(points)))
        estimation = REG.TransformationEstimationPointToPlane()
        if colors is not None:
            # texture pins the roll about the lumen and the slide along it, which a smooth tube's
            # geometry leaves free (Park et al.'s coloured ICP)
            source.point.colors = o3c.Tensor(np.ascontiguousarray(colors))
            estimation = REG.TransformationEstimationForColoredICP(self.cfg.geometric_weight)
        T = o3c.Tensor(init)
        # optionally coarse to fine: a wide correspondence radius first, then the narrow one
        fine = self.cfg.max_correspondence_rel * self.scale
        for radius in (self.cfg.coarse_factor * fine, fine) if self.cfg.coarse_factor > 1 else (fine,):
            result = REG.icp(
                source,
                target,
                radius,
                T,
                estimation,
                REG.ICPConvergenceCriteria(
                    relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=self.cfg.iterations
                ),
            )
            T = result.transformation
        return result.transformation.numpy().astype(np.float64), float(result.fitness), float(result.inlier_rmse)

    def _icp_legacy(
        self, points: np.ndarray, target: o3d.geometry.PointCloud, init: np.ndarray, colors: np.ndarray | None = None
    ):
        """``_icp`` against a keyframe's legacy cloud: the same point-to-plane or coloured ICP
        (Park et al.), in Open3D's legacy pipeline."""
        legacy = o3d.pipelines.registration
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        fine = self.cfg.max_correspondence_rel * self.scale
        T = np.asarray(init, np.float64)
        for radius in (self.cfg.coarse_factor * fine, fine) if self.cfg.coarse_factor > 1 else (fine,):
            criteria = legacy.ICPConvergenceCriteria(
                relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=self.cfg.iterations
            )
            try:
                if colors is not None:
                    source.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
                    result = legacy.registration_colored_icp(
                        source,
                        target,
                        radius,
                        T,
                        legacy.TransformationEstimationForColoredICP(self.cfg.geometric_weight),
                        criteria,
                    )
                else:
                    result = legacy.registration_icp(
                        source, target, radius, T, legacy.TransformationEstimationPointToPlane(), criteria
                    )
            except RuntimeError as e:  # coloured ICP raises when no point is within the radius
                if "correspondence" not in str(e).lower():
                    raise
                return np.asarray(init, np.float64), 0.0, float("inf")  # nothing met: lost (overlap 0)
            T = result.transformation
        return np.asarray(result.transformation, np.float64), float(result.fitness), float(result.inlier_rmse)

    def _odometry(self, small_depth, small_rgb, model, T_guess):
        odo = o3d.t.pipelines.odometry
        src = o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3c.Tensor(small_rgb.astype(np.float32) / 255)),
            o3d.t.geometry.Image(o3c.Tensor(small_depth.astype(np.float32))),
        )
        tgt = o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(model.color.astype(np.float32)))),
            o3d.t.geometry.Image(o3c.Tensor(model.depth.astype(np.float32))),
        )
        result = odo.rgbd_odometry_multi_scale(
            src,
            tgt,
            o3c.Tensor(self.small.K),
            o3c.Tensor(np.eye(4)),
            1.0,
            float(self.scale * 10),
            [odo.OdometryConvergenceCriteria(20), odo.OdometryConvergenceCriteria(10)],
            odo.Method.PointToPlane,
            odo.OdometryLossParams(depth_outlier_trunc=self.cfg.max_correspondence_rel * self.scale),
        )
        T_guess_cam = result.transformation.numpy().astype(np.float64)  # this frame -> the view rendered at the guess
        return T_guess @ T_guess_cam, float(result.fitness), float(result.inlier_rmse)


class GuessTracker(Tracker):
    """``none``: the guess as it is, unless the motion is implausible or (with PoseNet's motion
    and the previous frame) the image does not agree with it."""

    method = "none"

    def track(
        self, depth, rgb, T_guess, volume, young=False, T_prev=None, prev_rgb=None, T_cur_prev=None
    ) -> TrackResult:
        result = self._plausible(T_guess, T_prev)
        if result.state == TRACKED and prev_rgb is not None and T_cur_prev is not None:
            residual = self.photometric_residual(depth, rgb, prev_rgb, T_cur_prev)
            result.residual = residual
            if residual > self.cfg.max_photometric:
                return TrackResult(
                    T_guess,
                    LOST,
                    False,
                    0.0,
                    residual,
                    f"the motion does not explain the image (photometric error {residual:.3f} "
                    f"> {self.cfg.max_photometric})",
                )
        return result


class KeyframeTracker(Tracker):
    """``keyframe``: coloured ICP against the last keyframe's own depth; a new keyframe when the
    overlap or the distance from it says the view has moved on."""

    method = "keyframe"

    def refine(self, depth, rgb, points, valid, T_guess, volume, young, T_prev) -> TrackResult:
        if self.keyframe is None:
            return TrackResult(T_guess, TRACKED, False, 0.0, 0.0, "no keyframe yet")
        T_key_cam = invert_pose(self.keyframe.T_world_cam) @ T_guess
        colors = self.small_image(rgb)[valid].astype(np.float32) / 255 if self.cfg.photometric else None
        T_key_cam, overlap, residual = self._icp(points[valid], self.cloud(self.keyframe), T_key_cam, colors)
        return self._judge(self.keyframe.T_world_cam @ T_key_cam, T_guess, overlap, residual)

    def accept(self, depth, rgb, T_world_cam, result, volume) -> None:
        if self.keyframe is not None and result.refined:
            moved = np.linalg.norm((invert_pose(self.keyframe.T_world_cam) @ T_world_cam)[:3, 3])
            if result.overlap >= self.cfg.keyframe_overlap and moved < self.cfg.keyframe_distance_rel * self.scale:
                return
        self._make_keyframe(depth, rgb, T_world_cam, volume)


@dataclass
class Anchor:
    """A keyframe kept along the path (``TrackerConfig.revisit``) and how far the camera had
    travelled when it was taken."""

    key: Keyframe
    travelled: float
    cloud: o3d.geometry.PointCloud | None = None
    """The key's view at ICP's width (``TRACKING_WIDTH``), built on the first revisit: what a revisit aligns to."""


class FrameTracker(Tracker):
    """``frame`` (network depth): aligned (RGB-D odometry, or ICP) to the keyframe after this frame's
    depth is scaled to it (``depth_gain``, pulled ``scale_anchor`` toward the network's own scale);
    every ``icp_every``-th frame only, PoseNet's guess between; the image must agree with the result.
    With ``revisit``, a frame back near an anchor it left long ago is aligned to that anchor too."""

    method = "frame"

    def __init__(self, cfg: TrackerConfig, intrinsics: Intrinsics, scale: float, view: float = 1.0) -> None:
        super().__init__(cfg, intrinsics, scale, view)
        self.skipped = 0  # frames since the last ICP (icp_every)
        self.anchors: list[Anchor] = []
        self.travelled = 0.0  # path length of the accepted poses (depth units)
        self._last_accepted: np.ndarray | None = None
        self._since_revisit = 0
        self.revisits = 0  # frames placed by an anchor (revisit or relocalisation)
        self.odometry_failures = 0  # alignments where RGB-D odometry could not solve and ICP stood in
        self._since_key = 0  # aligned frames since the keyframe (keyframe_every)
        self._latest = None  # the last aligned frame when it is not the keyframe
        self._after_gap = False  # frames passed over since the last aligned one (odometry_iterations_gap)
        self._iterations = cfg.odometry_iterations

    def refine(self, depth, rgb, points, valid, T_guess, volume, young, T_prev) -> TrackResult:
        if self.keyframe is None:
            return TrackResult(T_guess, TRACKED, False, 0.0, 0.0, "no keyframe yet")
        T_key_cam = invert_pose(self.keyframe.T_world_cam) @ T_guess
        gain = self.depth_gain(self.small_image(depth), T_key_cam) ** (1 - self.cfg.scale_anchor)
        self._iterations = self.cfg.odometry_iterations_gap if self._after_gap else self.cfg.odometry_iterations
        self._after_gap = False
        if self.skipped + 1 < self.cfg.icp_every:
            # between ICP frames: PoseNet's guess, the depth still rescaled to the last ICP frame
            self.skipped += 1
            result = self._plausible(T_guess, T_prev)
        else:
            self.skipped = 0
            colors = self.small_image(rgb)[valid].astype(np.float32) / 255 if self.cfg.photometric else None
            T_key_cam, overlap, residual = self._align(gain, depth, rgb, points, valid, T_key_cam, colors)
            for _ in range(self.cfg.gain_passes - 1):  # the gain again at the aligned pose, and align from there
                gain = self.depth_gain(self.small_image(depth), T_key_cam) ** (1 - self.cfg.scale_anchor)
                T_key_cam, overlap, residual = self._align(gain, depth, rgb, points, valid, T_key_cam, colors)
            result = self._judge(self.keyframe.T_world_cam @ T_key_cam, T_guess, overlap, residual)
            if result.state != TRACKED and self.cfg.retry_from_keyframe:
                # PoseNet's guess can be far off after frames it could not read (water, a
                # red-out that passed the check): ICP again from the last tracked pose itself
                retry_gain = self.depth_gain(self.small_image(depth), np.eye(4)) ** (1 - self.cfg.scale_anchor)
                T_key_cam, overlap, residual = self._align(retry_gain, depth, rgb, points, valid, np.eye(4), colors)
                retry = self._judge(self.keyframe.T_world_cam @ T_key_cam, self.keyframe.T_world_cam, overlap, residual)
                if retry.state == TRACKED:
                    result, gain, T_guess = retry, retry_gain, self.keyframe.T_world_cam
        if result.state == TRACKED:
            # tubes look alike: ICP (or PoseNet) can place a frame of another place; the image must agree too
            result = self._image_agrees(result, gain * depth, rgb, T_guess)
            result.depth_gain = gain if result.state == TRACKED else 1.0
        if self.cfg.revisit and result.refined:
            result = self._revisit(result, depth, rgb, points, valid, T_guess)
        if (
            result.state != TRACKED
            and result.refined
            and self.cfg.rekey_on_loss
            and self._plausible(T_guess, self.keyframe.T_world_cam).state == TRACKED
        ):
            # the next frames align to this one where it was guessed to be (tracker.rekey_on_loss),
            # unless the guess is further from the target than a frame can move
            self._make_keyframe(depth, rgb, T_guess, volume)
            self._latest, self._since_key = None, 0
        elif result.state != TRACKED:
            self.gap()
        return result

    def gap(self) -> None:
        """After frames passed over, the next frame aligns to the last tracked frame, not to an
        older keyframe (``keyframe_every``): the camera has moved on meanwhile; and its odometry
        runs ``odometry_iterations_gap``, its guess being further off."""
        self._after_gap = True
        if self._latest is not None:
            self._make_keyframe(*self._latest)
            self._latest, self._since_key = None, 0

    # -- revisits (cfg.revisit) --------------------------------------------------------------------
    def _near(self, T: np.ndarray, a: Anchor, radius: float) -> float | None:
        """Distance from pose ``T`` to anchor ``a`` when within ``radius`` and looking the same way."""
        d = float(np.linalg.norm(T[:3, 3] - a.key.T_world_cam[:3, 3]))
        if d > radius or float(T[:3, 2] @ a.key.T_world_cam[:3, 2]) < np.cos(np.radians(self.cfg.revisit_max_deg)):
            return None
        return d

    def _revisit(self, result: TrackResult, depth, rgb, points, valid, T_guess) -> TrackResult:
        """A tracked frame back near an anchor left long ago, or a lost one near any anchor,
        aligned to the anchor; its result replaces ``result`` when it passes every check."""
        lost = result.state != TRACKED
        if lost and not self.cfg.relocalise:
            return result
        T = T_guess if lost else result.T_world_cam
        if not lost:
            self._since_revisit += 1
            if self._since_revisit < self.cfg.revisit_every:
                return result
        radius = self.cfg.revisit_radius_rel * self.scale
        found = []
        for a in self.anchors:
            d = self._near(T, a, radius)
            if d is None or a.key is self.keyframe:
                continue
            since = self.travelled - a.travelled
            if lost or (since > self.cfg.revisit_path_rel * self.scale and since > 3 * d):
                found.append((d, a))
        if not found:
            return result
        self._since_revisit = 0
        # ICP at its own width: at the odometry's it cost about 200 ms a try on two cores, 20 times an alignment
        k = self._icp_step
        points, valid = points[::k, ::k], valid[::k, ::k]
        colors = self.small_image(rgb)[::k, ::k][valid].astype(np.float32) / 255 if self.cfg.photometric else None
        for _, a in sorted(found, key=lambda f: f[0])[: 2 if lost else 1]:
            T_a_cam = invert_pose(a.key.T_world_cam) @ T
            gain = depth_gain(a.key.points, invert_pose(T_a_cam), self.small_image(depth), self.small.K) ** (
                1 - self.cfg.scale_anchor
            )
            T_a_cam, overlap, residual = self._icp(gain * points[valid], self._anchor_cloud(a), T_a_cam, colors)
            placed = self._judge(a.key.T_world_cam @ T_a_cam, T, overlap, residual)
            if placed.state != TRACKED or overlap < self.cfg.keyframe_overlap:
                continue
            photometric = self.photometric_residual(
                gain * depth, rgb, a.key.rgb, invert_pose(placed.T_world_cam) @ a.key.T_world_cam
            )
            if photometric > self.cfg.max_photometric:
                continue
            placed.anchored = True
            placed.depth_gain, placed.reason = (
                gain,
                "relocalised against the map" if lost else "revisit: aligned to the map",
            )
            self.revisits += 1
            return placed
        return result

    @property
    def _icp_step(self) -> int:
        """Every how many points of the decimated image a revisit's ICP takes (``TRACKING_WIDTH``)."""
        return max(1, self.small.width // TRACKING_WIDTH)

    def _anchor_cloud(self, a: Anchor) -> o3d.geometry.PointCloud:
        """``a.cloud``: the anchor's decimated depth taken every ``_icp_step``-th pixel, with its normals (and
        colours), built on first use."""
        if a.cloud is None:
            k = self._icp_step
            depth = a.key.depth[::k, ::k]
            K = self.small.K.copy()
            K[:2] /= k  # pixel (u, v) here is pixel (k u, k v) of the decimated image
            points, normals, colors = self._surface(
                backproject(depth, K).astype(np.float32), depth > 0, self.small_image(a.key.rgb)[::k, ::k]
            )
            a.cloud = self.cloud(Keyframe(a.key.T_world_cam, None, points, normals=normals, colors=colors))
        return a.cloud

    def _align(self, gain, depth, rgb, points, valid, T_key_cam, colors):
        """This frame (its depth times ``gain``) aligned to the keyframe from ``T_key_cam``: ICP
        of the points, or RGB-D odometry of the images (``aligner``)."""
        if self.cfg.aligner == "odometry":
            try:
                return self._frame_odometry(
                    gain * np.where(valid, self.small_image(depth), 0), self.small_image(rgb), T_key_cam
                )
            except (
                RuntimeError
            ) as e:  # "Singular 6x6 linear system": too little texture or depth met; the points may still align
                if "singular" not in str(e).lower():
                    raise
                self.odometry_failures += 1
        return self._icp(gain * points[valid], self.cloud(self.keyframe), T_key_cam, colors)

    def _frame_odometry(self, small_depth: np.ndarray, small_rgb: np.ndarray, T_key_cam: np.ndarray):
        """Open3D's RGB-D odometry of this frame against the keyframe's image and depth, from the guess."""
        odo = o3d.t.pipelines.odometry
        key = self.keyframe

        def rgbd(rgb, depth):
            image = rgb.astype(np.float32) / 255
            if self.cfg.odometry_gain:
                # each image's brightness over its median, where its depth is: a light whose gain
                # swings between frames (flicker, auto-gain) would otherwise read as motion
                seen = depth > 0
                r, g, b = image[..., 0][seen], image[..., 1][seen], image[..., 2][seen]
                level = (
                    float(np.median((r + g + b) / np.float32(3))) if seen.any() else 0.0
                )  # image[seen].mean(-1), bit for bit
                image = np.clip(image * (0.5 / level), 0, 1) if level > 1e-3 else image
            return o3d.t.geometry.RGBDImage(
                o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(image))),
                o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth.astype(np.float32)))),
            )

        if key.rgbd is None:
            key.rgbd = rgbd(self.small_image(key.rgb), key.depth)
        method = {"intensity": odo.Method.Intensity, "hybrid": odo.Method.Hybrid}[self.cfg.odometry_method]
        result = odo.rgbd_odometry_multi_scale(
            rgbd(small_rgb, small_depth),
            key.rgbd,
            o3c.Tensor(self.small.K),
            o3c.Tensor(np.ascontiguousarray(T_key_cam)),
            1.0,
            float(self.scale * 10),
            [odo.OdometryConvergenceCriteria(it) for it in self._iterations],
            method,
            odo.OdometryLossParams(
                depth_outlier_trunc=self.cfg.max_correspondence_rel * self.scale,
                depth_huber_delta=self.cfg.odometry_depth_huber_rel * self.scale,
                intensity_huber_delta=self.cfg.odometry_intensity_huber,
            ),
        )
        return result.transformation.numpy().astype(np.float64), float(result.fitness), float(result.inlier_rmse)

    def depth_gain(self, small_depth: np.ndarray, T_key_cam: np.ndarray) -> float:
        """The factor that brings this frame's depth to the keyframe's: the keyframe's points seen
        from the guessed pose, their depth against this frame's depth at the same pixels (median
        ratio). A network's depth scale wobbles by 5-8% (std) from frame to frame on the phantom
        validation colons, more than rigid ICP can absorb. 1 when too few pixels overlap."""
        return depth_gain(self.keyframe.points, invert_pose(T_key_cam), small_depth, self.small.K)

    def _image_agrees(
        self, result: TrackResult, depth: np.ndarray, rgb: np.ndarray, T_guess: np.ndarray
    ) -> TrackResult:
        """``result``, or lost (at the guess) when the keyframe's image, warped into this frame by
        its (scaled) depth and the result's pose, differs from it by more than ``max_photometric``."""
        photometric = self.photometric_residual(
            depth, rgb, self.keyframe.rgb, invert_pose(result.T_world_cam) @ self.keyframe.T_world_cam
        )
        if photometric <= self.cfg.max_photometric:
            return result
        reason = (
            f"the motion does not explain the image (photometric error {photometric:.3f} > {self.cfg.max_photometric})"
        )
        return TrackResult(T_guess, LOST, result.refined, result.overlap, result.residual, reason)

    def accept(self, depth, rgb, T_world_cam, result, volume) -> None:
        if self._last_accepted is not None:
            self.travelled += float(np.linalg.norm(T_world_cam[:3, 3] - self._last_accepted[:3, 3]))
        self._last_accepted = T_world_cam
        if self.keyframe is not None and not result.refined:
            return  # a frame between ICP frames (icp_every): the next one still aligns to the last ICP frame
        self._since_key += 1
        if self.keyframe is not None and self.cfg.keyframe_min_points:
            _, valid = self.points(depth, volume)
            if valid.sum() < self.cfg.keyframe_min_points * len(self.keyframe.points):
                return  # much of it hidden (water, bubbles): the next frame aligns to the fuller view
        if self.keyframe is not None and self._since_key < self.cfg.keyframe_every and not result.anchored:
            self._latest = (depth, rgb, T_world_cam, volume)  # the keyframe to be, should a gap come next
            return
        self._latest = None
        self._make_keyframe(depth, rgb, T_world_cam, volume)
        self._since_key = 0
        if self.cfg.revisit:
            spacing = self.cfg.anchor_spacing_rel * self.scale
            if not any(self._near(T_world_cam, a, spacing) is not None for a in self.anchors):
                self.anchors.append(Anchor(self.keyframe, self.travelled))

    def reset(self) -> None:
        super().reset()
        self.skipped = 0
        self.anchors, self.travelled, self._last_accepted, self._since_revisit, self._since_key = [], 0.0, None, 0, 0
        self._latest = None


class ModelTracker(Tracker):
    """``model_icp`` / ``model_odometry``: the TSDF ray-cast at the guessed pose, aligned to by
    ICP or by Open3D's projective RGB-D odometry."""

    method = "model_icp"

    def refine(self, depth, rgb, points, valid, T_guess, volume, young, T_prev) -> TrackResult:
        blocks = volume.frustum_blocks(self.small_image(depth), self.small.K, T_guess)
        model = volume.render(self.small.K, self.small.width, self.small.height, T_guess, blocks)
        have = model.depth > 0
        if have.mean() < self.cfg.min_model_pixels:
            if young:
                return TrackResult(T_guess, TRACKED, False, 0.0, 0.0, "model does not cover the view yet")
            return TrackResult(T_guess, LOST, False, float(have.mean()), 0.0, "the view is off the map")
        T, overlap, residual = self.align(depth, rgb, points, valid, model, have, T_guess)
        return self._judge(T, T_guess, overlap, residual)

    def align(self, depth, rgb, points, valid, model, have, T_guess):
        ok = have & np.isfinite(model.normals_world).all(-1)
        target = o3d.t.geometry.PointCloud(o3c.Tensor(np.ascontiguousarray(model.points_world[ok])))
        target.point.normals = o3c.Tensor(np.ascontiguousarray(model.normals_world[ok]))
        return self._icp(points[valid], target, T_guess)


class OdometryTracker(ModelTracker):
    method = "model_odometry"

    def __init__(self, cfg: TrackerConfig, intrinsics: Intrinsics, scale: float, view: float = 1.0) -> None:
        super().__init__(cfg, intrinsics, scale, view)
        self.odometry_failures = 0  # alignments where the odometry could not solve and ICP stood in

    def align(self, depth, rgb, points, valid, model, have, T_guess):
        try:
            return self._odometry(self.small_image(depth), self.small_image(rgb), model, T_guess)
        except RuntimeError as e:  # "Singular 6x6 linear system": as in the frame tracker, ICP stands in
            if "singular" not in str(e).lower():
                raise
            self.odometry_failures += 1
            return super().align(depth, rgb, points, valid, model, have, T_guess)


TRACKER_CLASSES: dict[str, type[Tracker]] = {
    c.method: c for c in (FrameTracker, KeyframeTracker, ModelTracker, OdometryTracker, GuessTracker)
}


def guess_pose(
    truth: np.ndarray | None, last_good: np.ndarray | None, last_pose: np.ndarray | None, T_cur_prev: np.ndarray | None
) -> np.ndarray:
    """The pose a frame's alignment starts from: the true pose where given (``pose_source`` gt);
    PoseNet's motion from the previous usable frame chained on that frame's pose, the guess if it
    was lost (dead reckoning until the tracker locks on again); without PoseNet no motion (a
    constant-velocity guess fed the tracker's slide along the lumen back into itself)."""
    if truth is not None:
        return np.asarray(truth, np.float64)
    if last_good is None:
        return np.eye(4)
    if T_cur_prev is not None:
        return last_pose @ invert_pose(T_cur_prev)
    return last_good


def make_tracker(cfg: TrackerConfig, intrinsics: Intrinsics, scale: float, view: float = 1.0) -> Tracker:
    """The tracker of ``cfg.method`` (already resolved: ``fusion.config.resolve_tracker``)."""
    if cfg.method not in TRACKER_CLASSES:
        raise ValueError(
            f"tracker.method {cfg.method!r} is not one of {sorted(TRACKER_CLASSES)} (resolve 'auto' first)"
        )
    return TRACKER_CLASSES[cfg.method](cfg, intrinsics, scale, view)


def tracking_stride(width: int, height: int, view: float = 1.0, columns: int = TRACKING_WIDTH) -> int:
    """The largest pixel stride that keeps at least as many pixels inside the field of view
    (``view``: its share of the frame) as a grid of ``columns`` (``TRACKING_WIDTH``) over the whole
    frame: 4 at 288 x 224 (as tuned), 2 at 160 x 128, 3 at 288 x 224 behind a round border that
    shows 81% of it (on tuning colon 2002 as an MP4 with a border: 1.370 mm against 1.918 at 4)."""
    target = columns * columns * height / width
    return max(1, int(np.floor(np.sqrt(max(view, 1e-3) * width * height / target) + 1e-6)))
