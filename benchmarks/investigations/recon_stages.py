"""Per-stage cost of the reconstruction along a long phantom run: does a frame get dearer as
the map grows? Prints median milliseconds per stage around frames 100, 1000 and 5000 (a
window of 50 frames each), mesher update times, and peak memory of both processes.

    .venv/bin/python benchmarks/investigations/recon_stages.py [--frames 5000] [--fps 20]
        [--depth-source gt|model] [--pose-source gt|track] [--model DIR] [--set KEY=VALUE]

Frames are rendered on the fly (not counted); ground-truth depth and pose by default, so the
figures isolate fusion, tracking and meshing from the network. ``--fps``: the frames are rendered
first (about 0.45 MB each, without normals) and then fed at that rate, as a stream arrives, so the
mesher (niced, in its own process) gets what a real-time session leaves it; the seconds between
its updates near the end are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from colde_core import overrides
from colde_core.phantom.simulate import PhantomConfig, build_phantom
from fusion.config import config_from_dict
from fusion.reconstruction import Reconstruction


def vm_hwm_mib(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def print_updates(updates: list, blocks: int, frames: int) -> None:
    """The mesher's updates: first and last costs, the last ten's medians, their spacing at the end."""
    mesh_ms = [u[2].get("mesh", 0) for u in updates]
    holes_ms = [u[2].get("holes", 0) for u in updates]
    carve_ms = [u[2].get("carve", 0) for u in updates]
    print(
        f"mesher: {len(updates)} updates; first/last mesh extraction {mesh_ms[0]:.0f} "
        f"/ {mesh_ms[-1]:.0f} ms, hole finding {holes_ms[0]:.0f} / {holes_ms[-1]:.0f} "
        "ms, "
        f"ray carving {carve_ms[0]:.0f} / {carve_ms[-1]:.0f} ms; last "
        f"mesh {updates[-1][1]} triangles; {blocks} blocks"
    )
    tail = updates[-10:]
    print(
        "last 10 updates, median ms: "
        + ", ".join(f"{k} {np.median([u[2].get(k, 0) for u in tail]):.0f}" for k in ("carve", "mesh", "holes"))
    )
    near_end = [u for u in updates if u[4] >= 0.9 * frames]
    if len(near_end) > 1:
        gaps = np.diff([u[3] for u in near_end])
        print(
            f"updates over the last 10% of the frames: {len(near_end)}, seconds "
            f"between them median {np.median(gaps):.2f}, max {gaps.max():.2f}"
        )


def stage_rows(timings: list[dict], stages: list[str], marks: list[int]) -> dict:
    """Median ms of each stage (and the total) over the 50 frames before each mark."""
    rows = {}
    for m in marks:
        window = timings[max(0, m - 50) : m]
        rows[m] = {s: float(np.median([t.get(s, 0.0) for t in window])) for s in stages}
        rows[m]["total"] = float(np.median([sum(t.values()) for t in window]))
    return rows


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--seed", type=int, default=4000)
    p.add_argument("--depth-source", default="gt")
    p.add_argument("--pose-source", default="gt")
    p.add_argument("--model")
    p.add_argument("--json")
    p.add_argument("--fps", type=float, help="feed pre-rendered frames at this rate (default: as fast as they fuse)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any fusion/config.py key, as colde-reconstruct takes it",
    )
    return p


def main() -> None:
    args = build_parser().parse_args()
    cfg = PhantomConfig(seed=args.seed, frames=args.frames)
    phantom = build_phantom(cfg)
    model = None
    if args.model:
        from colde_core.inference import ModelFolder

        model = ModelFolder(args.model)
    sources = {"depth_source": args.depth_source, "pose_source": args.pose_source}
    rc = config_from_dict({**overrides.nested(overrides.parse(args.set)), **sources})
    marks = [m for m in (100, 1000, 5000) if m <= args.frames]
    timings, updates, child_peak = [], [], 0.0
    t_render = 0.0
    rendered = None
    if args.fps:
        t0 = time.perf_counter()
        rendered = [replace(phantom.render_frame(i)[0], normals=None) for i in range(args.frames)]
        t_render = time.perf_counter() - t0
        print(f"  {args.frames} frames rendered in {t_render:.0f} s; feeding them at {args.fps:g} fps", flush=True)
    late = 0
    on_update = lambda u: updates.append(
        (u.version, len(u.triangles), u.timings_ms, time.perf_counter(), len(recon.frames))
    )  # noqa: E731
    with Reconstruction(phantom.intrinsics, rc, model=model, on_update=on_update) as recon:
        start = time.perf_counter()
        for i in range(args.frames):
            if rendered is not None:
                wait = start + i / args.fps - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    late += wait < -1.0 / args.fps  # more than a frame behind its time
                frame = rendered[i]
                rendered[i] = None
            else:
                t0 = time.perf_counter()
                frame, _ = phantom.render_frame(i)
                t_render += time.perf_counter() - t0
            r = recon.step(frame)
            timings.append(r.timings_ms)
            if recon.mesher.child_pid is not None and i % 100 == 0:
                child_peak = max(child_peak, vm_hwm_mib(recon.mesher.child_pid))
            if (i + 1) % 500 == 0:
                print(
                    f"  frame {i + 1}: {recon.volumes[-1].blocks if recon.volumes else 0} "
                    f"blocks, {len(recon.latest.triangles)} triangles in the latest "
                    "mesh",
                    flush=True,
                )
        if recon.mesher.child_pid is not None:
            child_peak = max(child_peak, vm_hwm_mib(recon.mesher.child_pid))
        blocks = sum(v.blocks for v in recon.volumes)
    stages = sorted(set().union(*timings))
    rows = stage_rows(timings, stages, marks)
    print(
        f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} "
        f"cores; depth {args.depth_source}, pose {args.pose_source}; 288 "
        f"x 224; rendering excluded ({args.frames / t_render:.1f} fps)"
    )
    print("frame  " + "  ".join(f"{s:>9}" for s in stages + ["total"]) + "   (median ms over the 50 frames before)")
    for m, row in rows.items():
        print(f"{m:>5}  " + "  ".join(f"{row[s]:9.2f}" for s in stages + ["total"]))
    if updates:
        print_updates(updates, blocks, args.frames)
    if rendered is not None:
        print(f"frames fed more than a frame late: {late} of {args.frames}")
    parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory: frame process {parent:.0f} MiB, mesher process {child_peak:.0f} MiB")
    if args.json:
        updates_json = [{"version": u[0], "triangles": u[1], "frames": u[4], **u[2]} for u in updates]
        peaks = {"frame": parent, "mesher": child_peak}
        Path(args.json).write_text(json.dumps({"rows": rows, "updates": updates_json, "peak_mib": peaks}, indent=2))


if __name__ == "__main__":
    main()
