"""Typed reconstruction configuration: one dataclass per component, composed in ReconConfig.

Every length is relative to the session's *depth scale* (the median depth of the first
frame with valid depth), so one config serves metric ground truth (mm) and a network's
relative, scale-consistent depth alike.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from colde_core import configio
from colde_core.quality import QualityConfig


@dataclass
class VolumeConfig:
    voxel_rel: float = 0.025
    """Voxel edge / depth scale (0.5 mm at a 20 mm median depth)."""
    trunc_voxels: float = 2.5
    """TSDF truncation, in voxels: wider bands smear surface past fold crests and hide small holes.
    Chosen in docs/experiments/2026-11-reconstruction-tuning.md."""
    depth_min_rel: float = 0.05
    """Depth nearer than this (x depth scale) is not integrated."""
    depth_max_rel: float = 2.5
    """Depth farther than this (x depth scale) is not integrated: far wall is noisy and dim.
    Used when the map has no metric scale (network depth, no calibration)."""
    depth_max_mm: float | None = 50.0
    """When the map is in known mm (ground-truth depth or poses, or ``mm_per_unit``): depth farther than this is not
    integrated, nor carved as seen, instead of ``depth_max_rel``. Wall seen from more than 5 cm is not surveyed (the
    phantom counts it so). History: 2026-12-21-settings-history.md."""

    def depth_max(self, scale: float, mm_per_unit: float | None = None) -> float:
        """The far limit in map units (``depth_max_mm`` when the map's mm are known)."""
        if mm_per_unit is not None and self.depth_max_mm is not None:
            return self.depth_max_mm / mm_per_unit
        return self.depth_max_rel * scale

    block_resolution: int = 8
    """Voxels per block edge (Open3D VoxelBlockGrid)."""
    max_blocks: int = 60000
    """Memory budget: at most this many voxel blocks (about 10 KiB each with colour)."""
    handover_blocks: int = 3000
    """At most this many changed blocks go to the mesher per update (about 30 MB, ~15 ms of copying
    on the frame path); a larger backlog (after a slow update) goes over the next updates."""
    preallocate: bool = True
    """The first map segment allocates its whole block budget up front (about 600 MiB at 60 000 blocks, ~0.3 s) at the
    session's first frame (not at its creation: an idle session stays small). History: 2026-12-21-settings-
    history.md."""
    weight_threshold: float = 1.0
    """Minimum fused weight for a voxel to produce surface."""
    max_view_angle_deg: float | None = 45.0
    """Network depth only: a pixel whose surface (the depth's own slope over ``slope_px`` pixels) the view ray meets
    more obliquely than this is not fused. History: 2026-12-21-settings-history.md."""
    slope_px: int = 8
    """Pixel spacing of the slope ``max_view_angle_deg`` reads (8 at 288 x 224: about 4 pixels of
    the shipped model's 160 x 128 output; 4 and 12 did no better)."""


Tracker = Literal["auto", "frame", "keyframe", "model_icp", "model_odometry", "none"]
TRACKERS = typing.get_args(Tracker)


@dataclass
class TrackerConfig:
    method: Tracker = "auto"
    """keyframe (ICP against the last keyframe), frame (against the previous frame, depth rescaled to it), model_icp,
    model_odometry (against the TSDF ray-cast), none (PoseNet alone), or auto (keyframe on true depth, else frame)."""
    icp_every: int = 1
    """frame method: ICP on every n-th frame only; the frames between take PoseNet's guess, with
    their depth still rescaled to the last ICP frame (a cheaper frame tracker for live use)."""
    scale_anchor: float = 0.02
    """frame method: each frame's depth gain is the ratio to the previous frame's raised to (1 - this), pulling the
    map's scale towards the network's own instead of letting it wander with the chain of ratios. History:
    2026-12-21-settings-history.md."""
    gain_passes: int = 2
    """Frame tracker: how many times the depth gain is read and the frame aligned, each pass reading the gain at the
    pose the previous pass found (1: the gain at PoseNet's guess only). History: 2026-12-21-settings-history.md."""
    retry_from_keyframe: bool = True
    """Frame tracker: when ICP from PoseNet's guess fails, align once more from the last tracked pose (the keyframe's)
    and keep that if it passes the checks. History: 2026-12-21-settings-history.md."""
    rekey_on_loss: bool = True
    """Frame tracker: a frame that could not be aligned becomes the next frames' target at its guessed pose, when
    that guess lies within a frame's plausible motion of the target. History: 2026-12-21-settings-history.md."""
    fov_margin_rel: float = 0.04
    """With a field-of-view mask, the tracker leaves out a band this wide (x the frame's width) along its edge and
    the overlays' (the map still fuses it). History: 2026-12-21-settings-history.md."""
    keyframe_every: int = 2
    """Frame tracker: an aligned frame becomes the keyframe, the next frames' target, only every n-th time (1: every
    one): the steps whose small errors add up along the path are fewer. History: 2026-12-21-settings-history.md."""
    keyframe_min_points: float = 0.9
    """Frame tracker: a tracked frame replaces the keyframe only with at least this share of the keyframe's valid
    points (0: always), so a frame half hidden by water or bubbles, though it aligned, does not become what the next
    frames align to. History: 2026-12-21-settings-history.md."""
    revisit: bool = True
    """Frame tracker: keep anchors along the path and, when the camera comes back near one it left long ago, align
    the frame to that anchor too and take its pose and scale. History: 2026-12-21-settings-history.md."""
    relocalise: bool = False
    """Revisit: a frame lost from the guess and the keyframe is tried against the two nearest anchors. Off: on the
    flicker clips of tuning colons 2002 and 2003 (the only artefact clips where it fired) it placed 12 and 7 frames
    and made the maps worse, 4.737 -> 5.257 mm and 2.708 -> 4.537 mm; on the back-and-forth clips it never fired."""
    anchor_spacing_rel: float = 0.2
    """Revisit: a new anchor only where none lies this close (x depth scale) looking the same way (within
    ``revisit_max_deg``); so a pass over wall already anchored adds none. History: 2026-12-21-settings-history.md."""
    revisit_path_rel: float = 1.5
    """Revisit: an anchor counts as left long ago when the path travelled since it is longer than
    this (x depth scale) and three times the distance to it (a forward withdrawal never qualifies)."""
    revisit_radius_rel: float = 0.4
    """Revisit: anchors within this distance (x depth scale) of the tracked pose are tried."""
    revisit_max_deg: float = 25.0
    """Revisit: ... and looking within this angle of its view direction."""
    revisit_every: int = 4
    """Revisit: at most every n-th tracked frame tries an anchor (one ICP each)."""
    stride: int | None = None
    """Alignment uses every n-th pixel of the frame, and the model is rendered at that size. History:
    2026-12-21-settings-history.md."""
    aligner: Literal["icp", "odometry"] = "odometry"
    """Frame tracker: odometry (Open3D's RGB-D odometry of the frame's image and scaled depth against the keyframe's,
    ``odometry_method``; falls back to ICP for a frame where its system is singular) or icp (coloured point-to-plane
    ICP of the points). History: 2026-12-21-settings-history.md."""
    odometry_method: Literal["hybrid", "intensity"] = "hybrid"
    """aligner odometry: hybrid (intensity and depth) or intensity."""
    odometry_iterations: tuple[int, ...] = (10, 5)
    """aligner odometry: iterations per pyramid level (Open3D's criteria list; one level each)."""
    odometry_iterations_gap: tuple[int, ...] = (20, 10)
    """aligner odometry: the iterations for a frame after a gap (frames passed over, answered light, skipped or lost
    since the last aligned one): its guess is PoseNet's motion chained over several frames, further off. History:
    2026-12-21-settings-history.md."""
    odometry_depth_huber_rel: float = 0.01
    """aligner odometry: the Huber threshold of its depth residuals (x depth scale). History: 2026-12-21-settings-
    history.md."""
    odometry_gain: bool = True
    """aligner odometry: scale each image's brightness to a median of 0.5 before aligning (and before the frame
    tracker's photometric check), so a global change of the light's gain between frames neither reads as motion nor
    fails the check. History: 2026-12-21-settings-history.md."""
    odometry_intensity_huber: float = 0.4
    """aligner odometry: the Huber threshold of its intensity residuals (grey, 0..1, after each image's median is
    brought to 0.5 by ``odometry_gain``). History: 2026-12-21-settings-history.md."""
    max_correspondence_rel: float = 0.08
    """ICP correspondence distance (x depth scale)."""
    iterations: int = 10
    """ICP iterations per level (10 and 20 gave the same figures on the test colons' ground-truth
    depth, and 1.78 / 1.79 mm on the validation colons' network depth; 10 is half the cost)."""
    pca_normals: bool = True
    """Keyframe normals by local plane fits (Open3D) rather than image-neighbour cross products."""
    photometric: bool = True
    """keyframe method: coloured ICP (geometry + texture) rather than geometry alone."""
    geometric_weight: float = 0.968
    """Coloured ICP's lambda: the weight of geometry against colour (Park et al.'s default)."""
    coarse_factor: float = 0.0
    """Above 1: first an ICP level with this many times the correspondence distance (it did
    not help on the phantom and doubles the cost, so it is off)."""
    min_overlap: float = 0.25
    """Tracking is lost when fewer of the frame's points than this find the model."""
    max_residual_rel: float = 0.04
    """... or their RMS distance exceeds this (x depth scale) ..."""
    max_jump_rel: float = 0.3
    """... or the refinement moves the camera farther than this from the guess (x depth scale) ..."""
    max_jump_deg: float = 15.0
    """... or turns it more than this."""
    keyframe_overlap: float = 0.8
    """A tracked frame whose overlap with the keyframe fell below this becomes the keyframe ..."""
    keyframe_distance_rel: float = 0.15
    """... as does one this far (x depth scale) from it."""
    max_photometric: float = 0.08
    """Methods none and frame: lost when the previous frame, warped by this frame's depth and the motion (PoseNet's,
    or the refined one), differs from it by more than this mean grey level (0..1). On the phantom test colons
    consecutive frames gave 0.026-0.046 with PoseNet's motion, frames of two colons 0.12-0.26."""
    min_model_pixels: float = 0.1
    """Below this share of the view rendered from the model, the guess is taken unrefined."""
    max_lost: int = 15
    """After this many lost frames in a row a new segment starts at the guessed pose."""


@dataclass
class HoleConfig:
    interval_s: float = 1.0
    """Mesh and hole report refresh period (the mesher process)."""
    mesher_threads: int = 1
    """Open3D (OpenMP) threads of the mesher process. One: it shares the cores with the frame path."""
    mesher_nice: int = 10
    """The mesher process's niceness: the frame path comes first, the mesh uses what is left."""
    cell_rel: float = 0.08
    """Unrolled-wall cell length along the path (x depth scale)."""
    angle_bins: int = 72
    """Cells around the lumen (5 degrees each)."""
    end_margin_rel: float = 0.8
    """Wall this close (x depth scale, along the path) to either end of the travelled path is
    not judged: the tube is open there."""
    judged_min_rel: float = 0.8
    """Coverage is given (``coverage.judged``) once the travelled segment between the two end margins is at least this
    long (x depth scale; the end margin's own length): over a shorter sliver of wall the figure is mostly where its
    two cut edges fall (hard-tune colons with segments of 0.3-0.8 margins: errors of +12.8, -4.3 and +8.2 points)."""
    min_area_rel: float = 0.05
    """Smallest reported hole, area / depth scale^2 (20 mm^2 at a 20 mm depth scale)."""
    centreline_smooth_rel: float = 2.0
    """Camera path smoothing window (x depth scale) before it serves as the centreline: the
    scope wobbles, and a wobbly centreline leaves cells that no wall maps to."""
    closing: int = 1
    """Morphological closing radius, cells, before hole components are taken."""
    method: Literal["frontier", "unrolled"] = "frontier"
    """frontier: holes are where unknown space meets the free space the rays carved (``fusion.freespace``, 3D; finds
    pockets behind overhanging folds); unrolled: unseen cells of the (path, angle) map of the wall (folds that do not
    overhang only). The unrolled map is the picture either way."""
    space_cell_rel: float = 0.05
    """Free-space grid cell (x depth scale; 1 mm at a 20 mm scale). At 0.1 the cells at a hole's
    rim held seen wall and sealed narrow pockets (two hard-tune colons: recall 0.38 at 20 mm^2)."""
    ray_stride: int = 8
    """Every n-th pixel's ray is carved into the free-space grid (two hard-tune colons, true depth:
    the same holes and coverage at 4 and 8; 8 costs a quarter). The rays are far apart at depth:
    ``ray_fill`` carves between them."""
    ray_fill: int = 4
    """Carve the beams between neighbouring rays too (``fusion.freespace.FreeSpace.carve``): past a depth of
    ``space_cell_rel x f / ray_stride`` the decimated rays are more than a cell apart, and the unknown cells between
    them, beside free ones, read as unseen wall. History: 2026-12-21-settings-history.md."""
    radial_min: float = 0.5
    """Frontier cells nearer the centreline than this share of the wall's radius are open lumen
    (the tube's far end, gaps between rays), not unseen wall."""
    shadow_rel: float = 0.2
    """From the frontier, the unseen space is followed this far (x depth scale, through unknown
    cells) toward the wall it hides: about the deepest fold. 0: the frontier alone."""
    lumen_diameter_mm: float = 50.0
    """The prior that gives sizes in cm when the map's metric scale is unknown (network depth, no calibration): the
    lumen measured on the map is taken to be this wide. History: 2026-12-21-settings-history.md."""
    unseen_area: Literal["auto", "frontier", "footprint"] = "auto"
    """How coverage counts the unseen wall of the travelled segment. History: 2026-12-21-settings-history.md."""
    looked: Literal["wall", "any", "off"] = "wall"
    """With ``unseen_area`` ``footprint``, wall the camera looked at within range but did not fuse. History:
    2026-12-21-settings-history.md."""
    hole_points: Literal["auto", "footprint", "space"] = "auto"
    """Where a hole's ``points`` lie: ``footprint`` (its cells on the unrolled wall), ``space`` (the unseen cells in
    3D), ``auto`` (``space`` where every pixel carves free space, else ``footprint``)."""
    frontier_link: float = 1.8
    """Frontier cells this close (x cell; 26-neighbours are 1.73) form one hole."""
    max_samples: int | None = 300_000
    """The hole finder reads at most this many wall samples, an even share of them (the wall's radius along the path,
    the seen share beside it, the picture): at frame 5000 of a long run the map held about 1.2 M and reading them all
    took most of a second an update. The 200-frame phantom colons hold fewer. None: all of them."""
    sample_rel: float | None = 0.025
    """The hole finder reads one mesh vertex per cube of this edge (x depth scale; one voxel),
    not every vertex: 26% fewer points on a test colon, the same hole recall and precision on
    the three (0.04 kept a third of the points but cost 3 false holes). None: every vertex."""


@dataclass
class ReconConfig:
    depth_source: Literal["model", "gt"] = "model"
    """model (ONNX) or gt (the sequence's ground-truth depth and normals)."""
    pose_source: Literal["track", "gt"] = "track"
    """track (PoseNet guess refined against the map) or gt."""
    depth_scale: float | None = None
    """Fix the depth scale instead of taking the first frame's median depth."""
    mm_per_unit: float | None = None
    """The map's metric scale when known (a calibration: a ruler, a known instrument width, a
    stereo scope), for hole sizes in cm; None: ground truth on a phantom, else the lumen prior
    (``holes.lumen_diameter_mm``)."""
    depth_power: float | None = None
    """Network depth only: each frame's depth d becomes m (d / m) ^ this before anything else (m: the model's
    ``depth_median``, else 1), undoing the network's compression of depth (near wall too far, far wall too near).
    None: the model's own ``depth_power`` from its model.json, 1 (as predicted) without one."""
    gt_scale: Literal["session", "frame"] = "session"
    """Network depth with ground-truth poses: the factor that puts the relative depth in mm is the
    first frame's median ratio to its truth (session), or re-fitted to every frame's truth (frame:
    an oracle, for benchmarks/depth_ceiling.py's bound on what the network's depth allows)."""
    steady_exposure: float | None = 0.2
    """Each frame's brightness scaled to a running mean of the frames before it (exponential, this much weight on the
    newest, in log brightness), before the networks, the tracker and the fusion see it: a light whose gain swings from
    frame to frame (flicker, an auto-gain hunting) reads as a steady one; None: off."""
    max_fov_deg: float | Literal["model"] | None = "model"
    """The widest horizontal field of view the undistorted frame keeps: a lens wider than this is undistorted to a
    pinhole of this field of view (the centre of the view; the rim is left out), not to the pinhole of its own K,
    whose rim a 140-degree lens stretches past anything the network saw. History: 2026-12-21-settings-history.md."""
    steady_quantile: float = 0.5
    """``steady_exposure``: the frame's brightness is this quantile of its pixel values inside the field of view (0.5:
    the median). History: 2026-12-21-settings-history.md."""
    deferred: bool | None = None
    """Answer each frame as soon as its networks ran (PoseNet's motion chained on the newest refined pose, its quick
    checks) and refine and fuse it behind the answer, on a thread of its own, the newest waiting frame first
    (``fusion.refiner``). History: 2026-12-21-settings-history.md."""
    refiner_nice: int = 0
    """Deferred: the refiner thread's niceness above the frame path's (Linux). 0: the map's refinement has the same
    share of a core as the frame path, so that another program busy on the machine does not starve the map (the frame
    path's own work is a few milliseconds a frame with ``live_depth`` "behind"); a higher value lets the answers come
    first and leaves the refiner what the other programs leave. History: 2026-12-21-settings-history.md."""
    refiner_hold: bool = True
    """Deferred: no new frame is prepared (decoded, through the networks) while the refiner is busy and another frame
    waits for it or is on its way (``Reconstruction.behind``); the frames that arrive meanwhile wait, the oldest
    dropped. History: 2026-12-21-settings-history.md."""
    live_motion: Literal["direct", "posenet"] = "direct"
    """Deferred: how a frame's motion is found while the last frame with depth was answered tracked. ``direct``: that
    frame warped onto it by its depth and the motion moved until the images agree (``fusion.direct``, a few
    milliseconds, no PoseNet); ``posenet``: PoseNet against the previous frame (tens of milliseconds on a slow CPU),
    as the first frame and every frame after a lost one are either way."""
    live_depth: Literal["behind", "inline"] = "behind"
    """Deferred, with ``live_motion`` "direct": when a frame's depth is computed while the frame before it was answered
    tracked. ``behind``: after its answer, on a thread of its own, for the newest answered frame whenever that thread
    is free (``fusion.live.DepthBehind``): no answer waits for the depth network; ``inline``: before its answer, on
    the frame path, as every frame's is either way after a lost one."""
    depth_window: int = 1
    """RNNSLAM-style windowed depth averaging over this many frames (7 in the paper's comparison); 1 = off."""
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    holes: HoleConfig = field(default_factory=HoleConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    """The per-frame check that keeps frames without geometry out (``colde_core.quality``)."""

    def validate(self) -> None:
        configio.check_choices(self, "config")  # every Literal field, from its type
        if self.holes.ray_stride < 1 or not self.holes.space_cell_rel > 0:
            raise ValueError(
                "holes.ray_stride must be at least 1 and holes.space_cell_rel "
                f"positive, got {self.holes.ray_stride}, {self.holes.space_cell_rel}"
            )
        if isinstance(self.holes.ray_fill, bool) or not isinstance(self.holes.ray_fill, int) or self.holes.ray_fill < 0:
            raise ValueError(
                f"holes.ray_fill must be a whole number, 0 or more (0: no beams carved), got {self.holes.ray_fill!r}"
            )
        if self.depth_power is not None and not self.depth_power > 0:
            raise ValueError(f"depth_power must be positive (1: depth as predicted) or null, got {self.depth_power}")
        f = self.max_fov_deg
        if f is not None and f != "model" and not (isinstance(f, (int, float)) and 10 <= f < 180):
            raise ValueError(f"max_fov_deg must be 'model', null or degrees in [10, 180), got {f!r}")
        if self.depth_window < 1:
            raise ValueError(f"depth_window must be at least 1, got {self.depth_window}")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {self.depth_scale}")
        if self.tracker.stride is not None and self.tracker.stride < 1:
            raise ValueError(f"tracker.stride must be at least 1 or null, got {self.tracker.stride}")
        for name in ("odometry_iterations", "odometry_iterations_gap"):
            its = getattr(self.tracker, name)
            if not its or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 1 for i in its):
                raise ValueError(f"tracker.{name} must be a list of iteration counts of at least 1, got {its!r}")
        if self.tracker.icp_every < 1:
            raise ValueError(f"tracker.icp_every must be at least 1, got {self.tracker.icp_every}")
        if not isinstance(self.tracker.keyframe_every, int) or self.tracker.keyframe_every < 1:
            raise ValueError(
                f"tracker.keyframe_every must be a whole number of at least 1, got {self.tracker.keyframe_every!r}"
            )
        a = self.volume.max_view_angle_deg
        if a is not None and not 0 < a <= 90:
            raise ValueError(f"volume.max_view_angle_deg must be in (0, 90] degrees or null, got {a}")
        if self.volume.slope_px < 1:
            raise ValueError(f"volume.slope_px must be at least 1, got {self.volume.slope_px}")
        if self.volume.max_blocks < 100:
            raise ValueError(f"volume.max_blocks must be at least 100, got {self.volume.max_blocks}")


USER_SETTINGS = (
    "depth_source",
    "pose_source",
    "mm_per_unit",
    "depth_power",
    "max_fov_deg",
    "deferred",
    "volume.voxel_rel",
    "volume.depth_max_mm",
    "volume.max_blocks",
    "tracker.method",
    "holes.interval_s",
    "holes.min_area_rel",
    "holes.lumen_diameter_mm",
    "quality.enabled",
)
"""The settings a user changes (``docs/reconstruction.md``, "Settings"). Every other field is a tuning
setting, chosen on the val/tune colons; why each value: docs/experiments/2026-12-21-settings-history.md."""


def setting_names(cls=None, prefix: str = "") -> list[str]:
    """Every setting of ``ReconConfig`` by its dotted name (``volume.voxel_rel``), in field order."""
    names = []
    for f in dataclasses.fields(cls or ReconConfig):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            names += setting_names(type(default), f"{prefix}{f.name}.")
        else:
            names.append(prefix + f.name)
    return names


def tuning_settings() -> list[str]:
    """The settings that are not ``USER_SETTINGS``: each was chosen on the val/tune colons."""
    return [n for n in setting_names() if n not in USER_SETTINGS]


def resolve_tracker(cfg: ReconConfig) -> ReconConfig:
    """``cfg`` with ``tracker.method`` made concrete, the one place ``auto`` is decided:
    ``keyframe`` on ground-truth depth and ``frame`` on the network's, live (where it runs
    behind the answers, ``deferred``) as offline. A concrete method is kept as it is."""
    if cfg.tracker.method != "auto":
        return cfg
    method = "keyframe" if cfg.depth_source == "gt" else "frame"
    return dataclasses.replace(cfg, tracker=dataclasses.replace(cfg.tracker, method=method))


def resolve_unseen_area(cfg: ReconConfig) -> ReconConfig:
    """``cfg`` with ``holes.unseen_area`` and ``holes.hole_points`` made concrete (see
    ``HoleConfig``): the frontier's surface and the unseen cells where every pixel carves
    (``volume.max_view_angle_deg`` None), the holes' footprint where only fused pixels do."""
    carves_all = cfg.volume.max_view_angle_deg is None
    holes = cfg.holes
    if holes.unseen_area == "auto":
        holes = dataclasses.replace(holes, unseen_area="frontier" if carves_all else "footprint")
    if holes.hole_points == "auto":  # the same reason: where every pixel carved, unseen space is the pocket
        holes = dataclasses.replace(holes, hole_points="space" if carves_all else "footprint")
    return dataclasses.replace(cfg, holes=holes)


def session_config(cfg: ReconConfig) -> ReconConfig:
    """``cfg`` checked and made concrete for one session: the tracker, no view-angle limit on true
    depth (it is for the network's), then the unseen area and hole points, which depend on it."""
    cfg = resolve_tracker(cfg)
    cfg.validate()
    if cfg.depth_source == "gt":
        cfg = dataclasses.replace(cfg, volume=dataclasses.replace(cfg.volume, max_view_angle_deg=None))
    return resolve_unseen_area(cfg)


def map_units(cfg: ReconConfig) -> tuple[float | None, str]:
    """The map's metric scale and its source: mm itself on ground-truth depth or poses, the
    config's calibration, or None (the hole finder then uses its lumen prior)."""
    if cfg.depth_source == "gt" or cfg.pose_source == "gt":
        return 1.0, "ground truth (the map is in mm)"
    if cfg.mm_per_unit is not None:
        return float(cfg.mm_per_unit), "calibration (mm_per_unit)"
    return None, ""


def live_config(cfg: ReconConfig) -> ReconConfig:
    """``cfg`` as the live service runs it: refined behind the answers (``deferred``) unless the
    config says otherwise."""
    cfg = resolve_tracker(cfg)
    return cfg if cfg.deferred is not None else dataclasses.replace(cfg, deferred=True)


def config_from_dict(data: dict) -> ReconConfig:
    """A ReconConfig from nested JSON-like values (``colde_core.configio``); an unknown key or
    a value of the wrong type is an error naming it."""
    cfg = configio.from_dict(ReconConfig, data, "config")
    cfg.validate()
    return cfg


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> ReconConfig:
    """Defaults, then the JSON file at ``path``, then ``overrides`` (nested, as ``--set`` gives)."""
    data = configio.read_json(path) if path else {}
    return config_from_dict(configio.merged(data, overrides or {}))
