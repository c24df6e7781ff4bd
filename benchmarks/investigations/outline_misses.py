"""Every report hole beside the truth: which ones miss the true unsurveyed wall, and what sets them apart.

    .venv/bin/python benchmarks/investigations/outline_misses.py out/wr-tune data/phantom/tune

``OUT`` holds one folder per clip as ``benchmarks/withdrawal_report.py --out`` writes them (``holes.json``,
``report.json``, ``trajectory.txt``, ``mesh.ply``). For each hole: its size (the run's own mm and the truth's),
where it sits along the travelled path, its share in view, whether ``colde-eval recon`` finds it on true
unsurveyed wall, whether its outline overlaps that wall in the thumbnail, and the distance (mm, after the
trajectory's Sim(3)) from its points to the nearest unsurveyed triangle of the travelled segment.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import open3d.core as o3c

from colde_core import tum
from fusion.config import HoleConfig
from fusion.evaluate import (
    align_trajectory,
    evaluate_reconstruction,
    first_view_depth,
    outline_overlaps,
    read_truth,
    true_holes,
)


def rows_for(out: Path, seq_path: Path) -> list[dict]:
    gt = read_truth(seq_path)
    _, (s, R, t), _, _ = align_trajectory(gt.by_frame, *tum.read(out / "trajectory.txt"))
    depth0 = first_view_depth(gt.seq, out)
    truth = true_holes(gt.vertices, gt.triangles, gt.surveyed, gt.poses, HoleConfig(), gt.seq, depth0)
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(truth["centroids"].astype(np.float32)))
    nns.knn_index()
    detail = {d["id"]: d for d in evaluate_reconstruction(out, seq_path)["holes"]["reported_detail"]}
    report = json.loads((out / "report.json").read_text())
    overlap = {r["id"]: r for r in outline_overlaps(report, seq_path)["per_hole"]}
    holes = {h["id"]: h for h in json.loads((out / "holes.json").read_text())["holes"]}
    frames = tum.read(out / "trajectory.txt")[0]
    rows = []
    for h in report["holes"]:
        raw = holes[h["id"]]
        pts = np.array(raw["points"], np.float64)
        pts = (s * (R @ pts.T)).T + t
        _, d2 = nns.knn_search(o3c.Tensor(pts.astype(np.float32)), 1)
        near = np.sqrt(d2.numpy().ravel())
        rows.append(
            {
                "clip": seq_path.name,
                "id": h["id"],
                "area_mm2": h["area_mm2"],
                "true_area_mm2": raw["area"] * s**2,
                "arc_deg": raw["arc_deg"],
                "length_mm": raw["length"] * s,
                "distance_mm": raw["distance"] * s,
                "age": int(frames[-1]) - raw["first_seen_frame"],
                "in_view": h.get("in_view"),
                "correct": detail[h["id"]]["correct"],
                "overlaps": overlap[h["id"]]["overlaps"],
                "covered": overlap[h["id"]]["covered"],
                "near_min_mm": float(near.min()),
                "near_med_mm": float(np.median(near)),
            }
        )
    return rows


def main() -> None:
    out, root = Path(sys.argv[1]), Path(sys.argv[2])
    rows = [r for clip in sorted(out.glob("seed-*")) for r in rows_for(clip, root / clip.name)]
    keys = list(rows[0])
    print(" ".join(f"{k[:9]:>9}" for k in keys))
    for r in rows:
        print(" ".join(f"{v:>9.3g}" if isinstance(v, float) else f"{str(v)[:9]:>9}" for v in r.values()))
    if len(sys.argv) > 3:
        Path(sys.argv[3]).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
