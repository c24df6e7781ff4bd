"""Offline reconstruction of a whole sequence or video into an output folder."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from colde_core import tum
from colde_core.fovmask import field_of_view
from colde_core.meshio import write_mesh
from fusion.config import ReconConfig
from fusion.holes import coverage_text
from fusion.picture import picture
from fusion.reconstruction import REJECTED, SKIPPED, Reconstruction
from fusion.report import Timeline, model_summary, withdrawal_report
from fusion.report_page import report_page

REPORT_SPEED_LIMIT_MM_S = 15.0
"""The withdrawal speed the offline report marks (the service's ``report_speed_limit_mm_s``)."""


def percentile_table(results) -> dict[str, dict[str, float]]:
    stages = sorted(set().union(*[r.timings_ms for r in results])) if results else []
    out = {}
    for name in stages:
        values = np.array([r.timings_ms[name] for r in results if name in r.timings_ms])
        out[name] = {
            "p50": float(np.percentile(values, 50)),
            "p95": float(np.percentile(values, 95)),
            "max": float(values.max()),
        }
    return out


def record(timeline: Timeline, recon: Reconstruction, frame, r, fps: float) -> None:
    """One frame's status, time and (every few frames) picture into the report's timeline."""
    t = frame.timestamp_s if frame.timestamp_s is not None else frame.index / (fps or 20.0)
    timeline.frame(r.index, t, r.status, r.error)
    if r.status != REJECTED and r.index % timeline.thumb_every == 0:
        timeline.picture(r.index, recon.camera.undistort(frame.rgb))
    timeline.covered(t, recon.latest.report.coverage)


def write_outputs(out: Path, name: str, update, frames, poses, camera, timeline: Timeline, counts, model) -> None:
    """mesh.ply, holes.json, trajectory.txt, picture.png, report.json and report.html."""
    write_mesh(out / "mesh.ply", update.vertices, update.triangles, update.colors)
    (out / "holes.json").write_text(json.dumps(update.report.to_json(), indent=2))
    tum.write(out / "trajectory.txt", frames, poses)
    img = picture(update.vertices, update.triangles, update.colors, poses, update.report, title=name)
    cv2.imwrite(str(out / "picture.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    content = withdrawal_report(
        name, timeline, update.report, frames, poses, camera, counts, model_summary(model), REPORT_SPEED_LIMIT_MM_S
    )
    (out / "report.json").write_text(json.dumps(content))
    (out / "report.html").write_text(report_page(content, img))


def reconstruct_sequence(seq, out: str | Path, cfg: ReconConfig, model=None, progress: bool = True) -> dict:
    """Run every frame of ``seq`` through a Reconstruction; write the outputs; return the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.perf_counter()
    mask, mask_source, _ = field_of_view(seq)
    if mask_source.startswith("found"):
        tqdm.write(f"{seq.name}: {mask_source}", file=sys.stderr)
    skipped: dict[str, list[int]] = {}
    with Reconstruction(seq.intrinsics, cfg, model=model, mask=mask) as recon:
        if recon.camera.narrowed:
            tqdm.write(
                f"{seq.name}: the lens is wider than max_fov_deg: undistorted "
                f"to a pinhole of {recon.camera.fov_deg:.0f} degrees across (the "
                "centre of the view)",
                file=sys.stderr,
            )
        bar = tqdm(range(len(seq)), desc="colde-reconstruct", unit="frame", disable=not progress)
        timeline = Timeline()
        for i in bar:
            frame = seq[i]
            r = recon.step(frame)
            results.append(r)
            record(timeline, recon, frame, r, seq.fps)
            if r.status == REJECTED:
                tqdm.write(f"frame {r.index}: rejected: {r.error}")
            elif r.status == SKIPPED:
                skipped.setdefault(r.error.split(" (")[0].split(":")[0], []).append(r.index)
            cov = recon.latest.report.coverage
            bar.set_postfix(state=r.status, coverage=coverage_text(cov), holes=cov["holes"], refresh=False)
        elapsed = time.perf_counter() - t0
        update = recon.finish()
        frames, poses = recon.trajectory()
        scale, counts, segments = recon.scale, dict(recon.counts), len(recon.volumes)
        camera = recon.camera.intrinsics
        ran = {
            "tracker": recon.cfg.tracker.method,
            "unseen_area": recon.cfg.holes.unseen_area,
            "hole_points": recon.cfg.holes.hole_points,  # what each "auto" became
            "undistorted_fov_deg": round(recon.camera.fov_deg, 1),
            "fov_narrowed": recon.camera.narrowed,
        }
    counts.update(received=len(results), processed=counts["tracked"] + counts["lost"])
    write_outputs(out, seq.name, update, frames, poses, camera, timeline, counts, model)
    summary = {
        "frames": len(results),
        "counts": counts,
        "segments": segments,
        "depth_scale": scale,
        "fps": len(results) / elapsed if elapsed > 0 else 0.0,
        "stage_ms": percentile_table(results),
        "mesh": {"vertices": len(update.vertices), "triangles": len(update.triangles), **update.timings_ms},
        "coverage": update.report.coverage,
        "holes": len(update.report.holes),
        "skipped": {why: {"frames": len(ix), "first": ix[:20]} for why, ix in skipped.items()},
        # frames the frame tracker placed against an anchor of the map (tracker.revisit)
        "placed_by_map": {
            kind: sum(1 for r in results if r.track is not None and r.track.reason.startswith(prefix))
            for kind, prefix in (("revisit", "revisit"), ("relocalised", "relocalised"))
        },
        "field_of_view": mask_source,
        "config": dataclasses.asdict(cfg),
        "resolved": ran,
        "model": str(model.path) if model is not None else None,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
