"""Phantom benchmark: rendering speed and ground-truth self-consistency, printed.

    .venv/bin/python benchmarks/phantom.py [--frames 200] [--width 288 --height 224] [--seed 0]

Prints render-only fps (ray casting, shading, exposure), end-to-end fps of `colde-sim`
(writing every PNG and the mesh), and the self-consistency figures the tests assert on.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from colde_core.geometry import backproject, camera_rays, transform_points
from colde_core.meshio import read_mesh
from colde_core.phantom import PhantomConfig, simulate
from colde_core.phantom.colon import face_normals
from colde_core.phantom.simulate import build_phantom
from colde_core.readers import ColdeSequence


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--width", type=int, default=288)
    p.add_argument("--height", type=int, default=224)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    cfg = PhantomConfig(seed=args.seed, frames=args.frames, width=args.width, height=args.height)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} "
        f"cores; {args.width} x {args.height}, {args.frames} frames, seed "
        f"{args.seed}"
    )

    phantom = build_phantom(cfg)
    phantom.render_frame(0)
    t0 = time.perf_counter()
    for i in range(args.frames):
        phantom.render_frame(i)
    render_fps = args.frames / (time.perf_counter() - t0)
    print(f"render only (ray cast + shade + expose): {render_fps:.1f} fps")

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "seq"
        t0 = time.perf_counter()
        summary = simulate(cfg, out, progress=False)
        total = time.perf_counter() - t0
        print(
            f"colde-sim end to end: frame loop {summary['render_fps']:.1f} fps (writing PNGs); "
            f"whole run {total:.1f} s including {summary['build_s']:.1f} s to build the colon and path"
        )
        consistency(out)


def consistency(root: Path) -> None:
    seq = ColdeSequence(root)
    vertices, faces = read_mesh(root / "mesh.ply")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    fn = face_normals(vertices, faces)
    dists, angles = [], []
    for i in np.linspace(0, len(seq) - 1, 10).astype(int):
        f = seq[int(i)]
        valid = f.depth_mm > 0
        pts = transform_points(f.T_world_cam, backproject(f.depth_mm, seq.intrinsics.K)[valid]).astype(np.float32)
        closest = scene.compute_closest_points(o3d.core.Tensor(pts))
        dists.append(np.linalg.norm(closest["points"].numpy() - pts, axis=1))
        n_cam = fn[closest["primitive_ids"].numpy().astype(np.int64)] @ f.T_world_cam[:3, :3]
        cos = np.sum(n_cam * f.normals[valid], axis=1) / np.linalg.norm(f.normals[valid], axis=1)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    d, a = np.concatenate(dists), np.concatenate(angles)
    print(f"depth back-projected onto mesh.ply: median {np.median(d):.4f} mm, p99 {np.percentile(d, 99):.4f} mm")
    print(f"normals vs mesh face normals: median {np.median(a):.2f} deg, p95 {np.percentile(a, 95):.2f} deg")
    surveyed = np.load(root / "surveyed.npy")
    hit = np.zeros_like(surveyed)
    K, w, h = seq.intrinsics.K, seq.intrinsics.width, seq.intrinsics.height
    for f in seq:
        dirs = camera_rays(K, w, h).reshape(-1, 3) @ f.T_world_cam[:3, :3].T
        rays = np.concatenate([np.broadcast_to(f.T_world_cam[:3, 3], dirs.shape), dirs], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t, ids = ans["t_hit"].numpy(), ans["primitive_ids"].numpy().astype(np.int64)
        hit[ids[np.isfinite(t) & (t < seq.survey_max_depth_mm)]] = True
    print(
        f"surveyed.npy vs an independent ray cast from poses.txt: {100 * np.mean(hit == surveyed):.3f}% "
        "of triangles agree; "
        f"{100 * surveyed.mean():.1f}% of the wall surveyed"
    )


if __name__ == "__main__":
    main()
