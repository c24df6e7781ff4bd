"""Score a reconstruction folder against a phantom's ground truth (``colde-eval recon``).

- trajectory: ATE RMSE after Sim(3) alignment (Umeyama) of the estimated camera centres to
  the true ones, also as a share of the true path length;
- surface: accuracy = distance of every reconstructed vertex (aligned) to the true mesh;
  completeness = area share of the *surveyed* true wall within ``tolerance`` mm of the
  reconstruction;
- holes: the true unsurveyed regions (``surveyed.npy``) inside the travelled path are found
  with the same unrolled-wall grid (built on the true trajectory); a true hole of at least
  ``min_hole_area`` mm^2 is recalled when a reported hole's points land on it, and a reported
  hole is correct when its points land on unsurveyed true wall (one cell of slack both ways).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from colde_core import tum
from colde_core.geometry import umeyama_sim3
from colde_core.readers import DatasetError, open_sequence
from fusion.config import HoleConfig
from fusion.holes import HoleFinder, close_wrapped, wrapped_components


def _scene(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(vertices.astype(np.float32)), o3c.Tensor(triangles.astype(np.uint32)))
    return scene


def _distance(scene, points: np.ndarray) -> np.ndarray:
    if len(points) == 0:
        return np.zeros(0)
    return scene.compute_distance(o3c.Tensor(np.ascontiguousarray(points, np.float32))).numpy()


def _surface_samples(vertices: np.ndarray, triangles: np.ndarray, per_mm2: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples on triangles: points and the triangle each lies on."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = rng.poisson(area * per_mm2) + 1
    tri = np.repeat(np.arange(len(triangles)), n)
    r1, r2 = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
    pts = (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]
    return pts, tri


def evaluate_reconstruction(out: str | Path, sequence: str | Path, tolerance: float = 2.0, min_hole_area: float = 20.0, seed: int = 0) -> dict:
    out, seq_path = Path(out), Path(sequence)
    for name in ("mesh.ply", "trajectory.txt", "holes.json"):
        if not (out / name).is_file():
            raise FileNotFoundError(f"{out}: no {name} (not a colde-reconstruct output folder)")
    for name in ("poses.txt", "mesh.ply", "surveyed.npy"):
        if not (seq_path / name).is_file():
            raise DatasetError(f"{seq_path}: no {name}: recon evaluation needs a phantom sequence")
    seq = open_sequence(seq_path)
    gt_idx, gt_poses = tum.read(seq_path / "poses.txt")
    est_idx, est_poses = tum.read(out / "trajectory.txt")
    gt_by = {int(i): T for i, T in zip(gt_idx, gt_poses)}
    common = [int(i) for i in est_idx if int(i) in gt_by]
    if len(common) < 3:
        raise ValueError(f"only {len(common)} trajectory frames match the sequence's poses: cannot align")
    est_by = {int(i): T for i, T in zip(est_idx, est_poses)}
    src = np.array([est_by[i][:3, 3] for i in common])
    dst = np.array([gt_by[i][:3, 3] for i in common])
    s, R, t = umeyama_sim3(src, dst)
    aligned = (s * (R @ src.T)).T + t
    err = np.linalg.norm(aligned - dst, axis=1)
    all_gt = np.array([gt_by[int(i)][:3, 3] for i in sorted(gt_by)])
    path_len = float(np.linalg.norm(np.diff(all_gt[[i for i in range(len(all_gt))]], axis=0), axis=1).sum())
    ate = float(np.sqrt((err**2).mean()))

    gt_mesh = o3d.io.read_triangle_mesh(str(seq_path / "mesh.ply"))
    gv, gtri = np.asarray(gt_mesh.vertices), np.asarray(gt_mesh.triangles)
    surveyed = np.load(seq_path / "surveyed.npy")
    rec = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    rv = (s * (R @ np.asarray(rec.vertices).T)).T + t if len(rec.vertices) else np.zeros((0, 3))
    rtri = np.asarray(rec.triangles)
    acc = _distance(_scene(gv, gtri), rv)
    rng = np.random.default_rng(seed)
    samples, tri = _surface_samples(gv, gtri, per_mm2=8.0, rng=rng)
    seen_samples = samples[surveyed[tri]]
    complete = _distance(_scene(rv, rtri), seen_samples) <= tolerance if len(rtri) else np.zeros(len(seen_samples), bool)

    holes = _score_holes(out, seq, gt_by, common, s, R, t, samples, surveyed[tri], min_hole_area)
    return {
        "output": str(out),
        "sequence": str(seq_path),
        "frames_tracked": len(common),
        "frames_total": len(gt_by),
        "sim3_scale": s,
        "trajectory": {"ate_rmse_mm": ate, "path_length_mm": path_len, "ate_fraction_of_path": ate / path_len if path_len > 0 else float("nan")},
        "surface": {
            "accuracy_median_mm": float(np.median(acc)) if len(acc) else float("nan"),
            "accuracy_mean_mm": float(acc.mean()) if len(acc) else float("nan"),
            "accuracy_p90_mm": float(np.percentile(acc, 90)) if len(acc) else float("nan"),
            "completeness": float(complete.mean()) if len(complete) else 0.0,
            "tolerance_mm": tolerance,
        },
        "holes": holes,
    }


def _score_holes(out, seq, gt_by, common, s, R, t, samples, sample_seen, min_hole_area) -> dict:
    report = json.loads((out / "holes.json").read_text())
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    cfg = HoleConfig(**summary.get("config", {}).get("holes", {})) if summary.get("config") else HoleConfig()
    gt_poses = np.array([gt_by[i] for i in common])
    d0 = seq[common[0]].depth_mm
    scale = float(np.median(d0[d0 > 0])) if d0 is not None and (d0 > 0).any() else 20.0
    finder = HoleFinder(cfg, scale)
    grid = finder.grid_for(gt_poses[:, :3, 3], -gt_poses[:, :3, 1])
    if grid is None:
        return {"note": "path too short to judge holes", "true_holes": 0, "reported": len(report["holes"])}
    wall = close_wrapped(grid.mark(samples), cfg.closing)
    seen = close_wrapped(grid.mark(samples[sample_seen]), cfg.closing)
    judged = grid.judged_rows()[:, None] & wall
    unseen = judged & ~seen
    labels = wrapped_components(unseen)
    dtheta = 2 * np.pi / grid.bins
    _, _, r_all, rows_all = grid.line.unroll(samples)
    radius = finder.radius_by_row(grid, rows_all, r_all)
    true_holes = []
    for label in range(1, int(labels.max()) + 1):
        rr, cc = np.nonzero(labels == label)
        area = float(np.sum(grid.cell * radius[rr] * dtheta))
        true_holes.append((label, area))
    big = [(lab, a) for lab, a in true_holes if a >= min_hole_area]
    kernel = np.ones((3, 3), np.uint8)
    unseen_dilated = cv2.dilate(unseen.astype(np.uint8), kernel).astype(bool)
    hit_labels: set[int] = set()
    correct = 0
    judged_reported = 0
    details = []
    for h in report["holes"]:
        pts = np.array(h.get("points") or [h["center"]], np.float64)
        pts = (s * (R @ pts.T)).T + t
        rows, cols, inside = grid.cells(pts)
        rows, cols = rows[inside], cols[inside]
        if len(rows) == 0:
            continue
        judged_reported += 1
        ok = bool(unseen_dilated[rows, cols].any())
        correct += ok
        hits = set()
        for r, c in zip(rows, cols):
            window = labels[max(0, r - 1) : r + 2, [(c - 1) % grid.bins, c, (c + 1) % grid.bins]]
            hits.update(int(x) for x in np.unique(window) if x)
        hit_labels |= hits
        details.append({"id": h["id"], "area": h["area"] * s**2, "correct": ok, "true_holes_hit": sorted(hits)})
    recalled = sum(1 for lab, _ in big if lab in hit_labels)
    return {
        "min_hole_area_mm2": min_hole_area,
        "true_holes": len(big),
        "true_holes_any_size": len(true_holes),
        "true_unsurveyed_fraction": float(unseen.sum() / max(1, judged.sum())),
        "reported": len(report["holes"]),
        "reported_in_range": judged_reported,
        "recall": recalled / len(big) if big else float("nan"),
        "precision": correct / judged_reported if judged_reported else float("nan"),
        "reported_coverage": report.get("coverage", {}).get("fraction"),
        "true": [{"label": lab, "area_mm2": a, "recalled": lab in hit_labels} for lab, a in true_holes],
        "reported_detail": details,
        "grid": {"cell_mm": grid.cell, "angle_bins": grid.bins, "end_margin_mm": grid.margin},
    }
