"""Score a reconstruction folder against a phantom's ground truth (``colde-eval recon``).

- trajectory: ATE RMSE after Sim(3) alignment (Umeyama) of the estimated camera centres to
  the true ones, also as a share of the true path length;
- surface: accuracy = distance of every reconstructed vertex (aligned) to the true mesh;
  completeness = area share of the *surveyed* true wall within ``tolerance`` mm of the
  reconstruction;
- holes, in 3D on the true mesh: the travelled segment is the true wall whose nearest point
  of the true camera path lies at least the finder's end margin (read from the first frame as
  the run saw it, ``first_view_depth``) from either end (the tube is
  open there); its unsurveyed triangles (``surveyed.npy``) joined by shared edges are the true
  holes, with their area in mm^2. A true hole of at least ``min_hole_area`` mm^2 (and,
  separately, of 1 cm^2) is recalled when a reported hole has a point within ``match_mm`` of
  it; a reported hole is correct when one of its points lies within ``match_mm`` of unsurveyed
  wall of the segment. Nothing here unrolls the wall: a pocket behind an overhanging fold is
  its own hole even where its fold's front face was seen.
- units: the report's mm per map unit (ground truth, a calibration or the lumen prior) against
  the Sim(3) scale, which is the true one;
- coverage: the surveyed share of the travelled segment's area, against the report's
  ``coverage.fraction`` (the error in percentage points).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from colde_core import tum
from colde_core.geometry import invert_pose, project, transform_points, umeyama_sim3
from colde_core.meshio import read_mesh
from colde_core.readers import DatasetError, open_sequence
from fusion.config import HoleConfig
from fusion.holes import HoleFinder


def _scene(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(vertices.astype(np.float32)), o3c.Tensor(triangles.astype(np.uint32)))
    return scene


def _distance(scene, points: np.ndarray) -> np.ndarray:
    if len(points) == 0:
        return np.zeros(0)
    return scene.compute_distance(o3c.Tensor(np.ascontiguousarray(points, np.float32))).numpy()


def distances_to_mesh(vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Each point's distance (n,) to the triangle mesh (the accuracy and completeness measure)."""
    return _distance(_scene(vertices, triangles), points)


def _surface_samples(vertices: np.ndarray, triangles: np.ndarray, per_mm2: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples on triangles: points and the triangle each lies on."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = rng.poisson(area * per_mm2) + 1
    tri = np.repeat(np.arange(len(triangles)), n)
    r1, r2 = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
    pts = (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]
    return pts, tri


CLINICAL_HOLE_MM2 = 100.0
"""1 cm^2: the hole size the clinic cares about, always scored beside ``min_hole_area``."""
MATCH_MM = 5.0
"""A reported hole's point within this of true unsurveyed wall lands on it."""


def align_trajectory(gt_by: dict, est_idx, est_poses) -> tuple[list[int], tuple, float, float]:
    """(the frames both trajectories have, the Sim(3) (s, R, t) of Umeyama that maps the estimated
    camera centres onto the true ones, the ATE RMSE in mm, the true path's length in mm)."""
    common = [int(i) for i in est_idx if int(i) in gt_by]
    if len(common) < 3:
        raise ValueError(f"only {len(common)} trajectory frames match the sequence's poses: cannot align")
    est_by = {int(i): T for i, T in zip(est_idx, est_poses)}
    src = np.array([est_by[i][:3, 3] for i in common])
    dst = np.array([gt_by[i][:3, 3] for i in common])
    s, R, t = umeyama_sim3(src, dst)
    err = np.linalg.norm((s * (R @ src.T)).T + t - dst, axis=1)
    all_gt = np.array([gt_by[int(i)][:3, 3] for i in sorted(gt_by)])
    path_len = float(np.linalg.norm(np.diff(all_gt, axis=0), axis=1).sum())
    return common, (s, R, t), float(np.sqrt((err**2).mean())), path_len


@dataclass
class PhantomTruth:
    """A phantom sequence's ground truth, as the evaluations read it."""

    seq: object
    """The sequence (``colde_core.readers.open_sequence``)."""
    by_frame: dict[int, np.ndarray]
    """T_world_cam (4, 4) of each frame index (``poses.txt``)."""
    vertices: np.ndarray
    triangles: np.ndarray
    """The colon's mesh (``mesh.ply``)."""
    surveyed: np.ndarray
    """(T,) bool: the triangles some frame saw closer than the survey depth (``surveyed.npy``)."""

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) T_world_cam in frame order."""
        return np.array([self.by_frame[i] for i in sorted(self.by_frame)])


def read_truth(sequence: str | Path) -> PhantomTruth:
    """The ground truth of the phantom sequence folder ``sequence``."""
    seq_path = Path(sequence)
    gt_idx, gt_poses = tum.read(seq_path / "poses.txt")
    vertices, triangles = read_mesh(seq_path / "mesh.ply")
    return PhantomTruth(
        open_sequence(seq_path),
        {int(i): T for i, T in zip(gt_idx, gt_poses)},
        vertices,
        triangles,
        np.load(seq_path / "surveyed.npy"),
    )


def evaluate_reconstruction(
    out: str | Path,
    sequence: str | Path,
    tolerance: float = 2.0,
    min_hole_area: float = 20.0,
    seed: int = 0,
    match_mm: float = MATCH_MM,
) -> dict:
    out, seq_path = Path(out), Path(sequence)
    for name in ("mesh.ply", "trajectory.txt", "holes.json"):
        if not (out / name).is_file():
            raise FileNotFoundError(f"{out}: no {name} (not a colde-reconstruct output folder)")
    for name in ("poses.txt", "mesh.ply", "surveyed.npy"):
        if not (seq_path / name).is_file():
            raise DatasetError(f"{seq_path}: no {name}: recon evaluation needs a phantom sequence")
    gt = read_truth(seq_path)
    seq, gt_by, gv, gtri, surveyed = gt.seq, gt.by_frame, gt.vertices, gt.triangles, gt.surveyed
    common, (s, R, t), ate, path_len = align_trajectory(gt_by, *tum.read(out / "trajectory.txt"))
    rec_v, rtri = read_mesh(out / "mesh.ply")
    rv = (s * (R @ rec_v.T)).T + t if len(rec_v) else np.zeros((0, 3))
    acc = _distance(_scene(gv, gtri), rv)
    rng = np.random.default_rng(seed)
    samples, tri = _surface_samples(gv, gtri, per_mm2=8.0, rng=rng)
    seen_samples = samples[surveyed[tri]]
    complete = (
        _distance(_scene(rv, rtri), seen_samples) <= tolerance if len(rtri) else np.zeros(len(seen_samples), bool)
    )

    truth = true_holes(
        gv,
        gtri,
        surveyed,
        gt.poses,
        _hole_config(out),
        seq,
        first_view_depth(seq, out),
    )
    report = json.loads((out / "holes.json").read_text())
    reported_cov = report.get("coverage", {}).get("fraction")
    if truth is None:
        note = {"note": "the camera path is too short to judge holes", "reported": len(report["holes"])}
        holes, holes_1cm2, coverage = note, note, {"reported": reported_cov, "true": None, "error_points": None}
    else:
        holes = score_holes(report, truth, s, R, t, min_hole_area, match_mm)
        holes_1cm2 = score_holes(report, truth, s, R, t, CLINICAL_HOLE_MM2, match_mm)
        coverage = score_coverage(report, truth, s)
    mm = report.get("units", {}).get("mm_per_unit")
    units = {
        "reported_mm_per_unit": mm,
        "source": report.get("units", {}).get("source"),
        "true_mm_per_unit": s,
        "error": None if mm is None else mm / s - 1,
    }
    return {
        "output": str(out),
        "sequence": str(seq_path),
        "frames_tracked": len(common),
        "frames_total": len(gt_by),
        "sim3_scale": s,
        "trajectory": {
            "ate_rmse_mm": ate,
            "path_length_mm": path_len,
            "ate_fraction_of_path": ate / path_len if path_len > 0 else float("nan"),
        },
        "surface": {
            "accuracy_median_mm": float(np.median(acc)) if len(acc) else float("nan"),
            "accuracy_mean_mm": float(acc.mean()) if len(acc) else float("nan"),
            "accuracy_p90_mm": float(np.percentile(acc, 90)) if len(acc) else float("nan"),
            "completeness": float(complete.mean()) if len(complete) else 0.0,
            "tolerance_mm": tolerance,
        },
        "holes": holes,
        "holes_1cm2": holes_1cm2,
        "coverage": coverage,
        "units": units,
    }


def score_coverage(report: dict, truth: dict, s: float) -> dict:
    """The report's coverage against the truth's, in points, and the two areas behind each in mm^2
    (the report's after the Sim(3) scale ``s``): which side is off. No error where the report
    judged no coverage (too little of its path between the two end margins)."""
    cov = report.get("coverage", {})
    reported_cov = cov.get("fraction")
    judged = cov.get("judged", True) is not False
    coverage = {
        "reported": reported_cov,
        "true": truth["coverage"],
        "error_points": None if reported_cov is None or not judged else 100 * (reported_cov - truth["coverage"]),
    }
    if not judged:
        coverage["note"] = "the report judged no coverage: too little of its path lies between the two end margins"
    for key, true in (("seen", truth["seen_mm2"]), ("unseen", truth["unseen_mm2"])):
        reported = cov.get(f"{key}_area")
        coverage[f"{key}_mm2"] = {"reported": None if reported is None else float(reported) * s * s, "true": true}
    return coverage


def _hole_config(out: Path) -> HoleConfig:
    """The hole settings the run used (its summary.json), those this version knows: a folder
    written by another version may name settings it has not."""
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    known = {f.name for f in fields(HoleConfig)}
    ran = summary.get("config", {}).get("holes", {})
    unknown = sorted(set(ran) - known)
    if unknown:
        warnings.warn(
            f"{out}: summary.json names hole settings this version does not know, left out: {', '.join(unknown)}"
        )
    return HoleConfig(**{k: v for k, v in ran.items() if k in known})


def first_view_depth(seq, out: Path) -> np.ndarray | None:
    """The first frame's true depth as the run's camera saw it: through the lens model to the
    pinhole it undistorted to (``resolved.undistorted_fov_deg`` in its summary.json), where the
    sequence has a lens distortion or the run narrowed the view; the raw depth otherwise. The
    finder's end margin is a multiple of the depth scale it read from that view, and a fisheye
    or wide lens's raw frame, which sees the near wall at its rim, reads a smaller one."""
    d0 = seq[0].depth_mm
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    fov = summary.get("resolved", {}).get("undistorted_fov_deg")
    if d0 is None or (seq.intrinsics.distortion is None and not summary.get("resolved", {}).get("fov_narrowed")):
        return d0
    from fusion.reconstruction import Camera

    return Camera(seq.intrinsics, None, fov).undistort(d0, nearest=True)


def true_holes(
    vertices: np.ndarray,
    triangles: np.ndarray,
    surveyed: np.ndarray,
    poses: np.ndarray,
    cfg: HoleConfig,
    seq,
    depth0: np.ndarray | None = None,
) -> dict | None:
    """The phantom's unsurveyed regions of the travelled segment, in 3D (see the module's text);
    None when the path is too short to have a segment. ``depth0``: the first frame's true depth
    in the run's view (``first_view_depth``; default the sequence's raw first frame), which sets
    the finder's depth scale and so the end margin."""
    d0 = seq[0].depth_mm if depth0 is None else depth0
    scale = float(np.median(d0[d0 > 0])) if d0 is not None and (d0 > 0).any() else 20.0
    grid = HoleFinder(cfg, scale).grid_for(
        poses[:, :3, 3], -poses[:, :3, 1]
    )  # the finder's travelled path, on the truth
    if grid is None:
        return None
    line, margin = grid.line, grid.margin
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    s_tri, _, _, k = line.unroll((a + b + c) / 3)
    # beside the path: within the travelled range and in the slice of its nearest path sample
    # (a withdrawal that turns back ends mid-colon; the wall beyond the turn is not travelled)
    judged = (s_tri >= margin) & (s_tri <= line.length - margin) & (np.abs(s_tri - line.s[k]) <= line.step)
    unseen = judged & ~surveyed
    labels = np.full(len(triangles), -1)
    if unseen.any():
        sub = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles[unseen])
        )
        cluster, _, _ = sub.cluster_connected_triangles()
        labels[unseen] = np.asarray(cluster)
    n = int(labels.max()) + 1
    hole_area = np.bincount(labels[unseen], weights=area[unseen], minlength=n) if n else np.zeros(0)
    centroids = ((a + b + c) / 3)[unseen]
    return {
        "labels": labels[unseen],
        "triangles": np.flatnonzero(unseen),
        "centroids": centroids,
        "area_mm2": hole_area,
        "coverage": float(area[judged & surveyed].sum() / max(area[judged].sum(), 1e-9)),
        "seen_mm2": float(area[judged & surveyed].sum()),
        "unseen_mm2": float(area[unseen].sum()),
        "segment_mm2": float(area[judged].sum()),
        "path_mm": line.length,
        "end_margin_mm": margin,
    }


def score_holes(
    report: dict, truth: dict, s: float, R: np.ndarray, t: np.ndarray, min_area: float, match_mm: float = MATCH_MM
) -> dict:
    """Recall of the true holes of at least ``min_area`` mm^2, precision of the reported holes of
    at least that area (its own, in mm^2 after the Sim(3) scale), both within ``match_mm``."""
    areas = truth["area_mm2"]
    big = {int(k) for k in np.nonzero(areas >= min_area)[0]}
    if len(truth["centroids"]):
        nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(truth["centroids"].astype(np.float32)))
        nns.fixed_radius_index(match_mm)
    hit: set[int] = set()
    correct, judged_reported, details = 0, 0, []
    for h in report["holes"]:
        area_mm2 = h["area"] * s**2
        pts = np.array(h.get("points") or [h["center"]], np.float64)
        pts = (s * (R @ pts.T)).T + t
        labels: set[int] = set()
        if len(truth["centroids"]):
            idx, _, counts = nns.fixed_radius_search(o3c.Tensor(pts.astype(np.float32)), match_mm)
            labels = {int(x) for x in np.unique(truth["labels"][idx.numpy()])} if int(counts.numpy().sum()) else set()
        hit |= labels
        if area_mm2 >= min_area:
            judged_reported += 1
            correct += bool(labels)
        details.append(
            {"id": h["id"], "area_mm2": area_mm2, "correct": bool(labels), "true_holes_hit": sorted(labels & big)}
        )
    recalled = len(big & hit)
    return {
        "min_hole_area_mm2": min_area,
        "match_mm": match_mm,
        "true_holes": len(big),
        "true_holes_any_size": int(len(areas)),
        "reported": len(report["holes"]),
        "reported_in_range": judged_reported,
        "recalled": recalled,
        "correct": correct,
        "recall": recalled / len(big) if big else float("nan"),
        "precision": correct / judged_reported if judged_reported else float("nan"),
        "true": [{"label": int(k), "area_mm2": float(areas[k]), "recalled": int(k) in hit} for k in sorted(big)],
        "reported_detail": details,
    }


def outline_overlaps(report: dict, sequence: str | Path, hole_cfg: HoleConfig | None = None) -> dict:
    """Whether each report hole's thumbnail outline (``fusion.report``) lies on the true unsurveyed
    wall: the travelled segment's unsurveyed triangles (``true_holes``) projected with the true pose
    of the hole's ``best_frame`` and the report's camera, occlusion ignored (a hole behind a fold
    is hidden from every view). A hole overlaps when any pixel inside its outline is covered."""
    gt = read_truth(sequence)
    gt_by, gv, gtri, surveyed = gt.by_frame, gt.vertices, gt.triangles, gt.surveyed
    truth = true_holes(gv, gtri, surveyed, gt.poses, hole_cfg or HoleConfig(), gt.seq)
    unseen = gtri[truth["triangles"]] if truth is not None else gtri[~surveyed]
    cam = report["camera"]
    scale = cam["thumbnail_width"] / cam["width"]
    size = (round(cam["height"] * scale), cam["thumbnail_width"])
    K = np.array(cam["K"], np.float64)
    rows = []
    for hole in report["holes"]:
        outline = np.asarray(hole.get("outline") or [], np.int32)
        if hole.get("best_frame") is None or len(outline) < 3 or hole["best_frame"] not in gt_by:
            rows.append({"id": hole["id"], "overlaps": False, "covered": 0.0})
            continue
        T = gt_by[hole["best_frame"]]
        uv, z = project(transform_points(invert_pose(T), gv), K)
        front = (z > 1.0)[unseen].all(1)  # only these triangles are drawn
        uv = uv * scale
        wall = np.zeros(size, np.uint8)
        tris = np.clip(uv[unseen[front]], -1e4, 1e4).round().astype(np.int32)
        if len(tris):
            cv2.fillPoly(wall, list(tris.reshape(-1, 3, 1, 2)), 1)
        inside = np.zeros(size, np.uint8)
        cv2.fillPoly(inside, [outline.reshape(-1, 1, 2)], 1)
        covered = float((wall & inside).sum() / max(1, inside.sum()))
        rows.append({"id": hole["id"], "overlaps": bool((wall & inside).any()), "covered": round(covered, 3)})
    n = len(rows)
    return {
        "holes": n,
        "overlapping": sum(r["overlaps"] for r in rows),
        "share": sum(r["overlaps"] for r in rows) / n if n else None,
        "per_hole": rows,
    }
