"""Going back over wall already seen: forward, back over about 3 cm, forward again.

    .venv/bin/python benchmarks/investigations/revisit.py [--clip data/phantom/test/seed-3000] [--back-mm 30] [--out
        out/revisit] [--load N]

A phantom clip is replayed as a withdrawal that turns back: frames 0 .. a, then back to b (the
camera path between them ``--back-mm`` long), then forward to the end; written as its own
phantom sequence (the same colon, mesh and surveyed wall; the frames symlinked). Both that clip
and the plain one go through the live service (``benchmarks/live_map.py``: a real server, 20 fps,
a viewer poller; ``--load N``: N busy processes beside the server while it streams; ``--repeat N``: the
turned-back clip streamed N times, each into a session of its own, for the run-to-run spread) and
``colde-reconstruct``. Printed for each: the map's accuracy, completeness,
hole recall and precision at 1 cm^2, the coverage shown, and the **layering**: the map's wall
area within 2 mm of the true wall over the true wall area within 2 mm of the map (1: one layer;
a wall mapped twice, offset by drift, reads up to 2); and for a live map, the frames its refiner
placed against the map and those it passed over.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: the user benchmarks it builds on
from live_map import busy_processes, offline, scores, stream_live
from stream_load import free_port

from colde_core import tum
from colde_core.geometry import umeyama_sim3
from colde_core.meshio import read_mesh
from fusion.evaluate import distances_to_mesh, evaluate_reconstruction
from server.client import ColdeClient

BIN = Path(sys.executable).parent


def turn_back_order(positions: np.ndarray, back_mm: float) -> tuple[list[int], int, int]:
    """Frame order forward to a, back to b, forward to the end, where the path from b to a is
    ``back_mm`` long and a is three quarters of the way along the clip."""
    steps = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))]
    a = int(np.searchsorted(steps, 0.75 * steps[-1]))
    b = int(np.searchsorted(steps, steps[a] - back_mm))
    order = list(range(0, a + 1)) + list(range(a - 1, b - 1, -1)) + list(range(b + 1, len(positions)))
    return order, a, b


def leave_out(order: list[int], k: int | None) -> list[int]:
    """``order`` without its k-th frame (None or negative: all of it): a one-frame change to a replay."""
    return order if k is None or k < 0 else order[:k] + order[k + 1 :]


def write_reordered(src: Path, dst: Path, order: list[int]) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for name in ("camera.json", "mesh.ply", "surveyed.npy", "phantom.json"):
        if (src / name).exists():
            shutil.copy(src / name, dst / name)
    for part in ("rgb", "depth", "normals"):
        if not (src / part).is_dir():
            continue
        (dst / part).mkdir()
        ext = next((src / part).iterdir()).suffix
        for i, j in enumerate(order):
            os.symlink((src / part / f"{j:06d}{ext}").resolve(), dst / part / f"{i:06d}{ext}")
    idx, poses = tum.read(src / "poses.txt")
    by = {int(i): T for i, T in zip(idx, poses)}
    tum.write(dst / "poses.txt", list(range(len(order))), [by[j] for j in order])


def area_samples(vertices: np.ndarray, triangles: np.ndarray, per_mm2: float, rng) -> np.ndarray:
    """Points spread uniformly by area (a Poisson count per triangle, none forced)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = np.repeat(np.arange(len(triangles)), rng.poisson(area * per_mm2))
    r1, r2 = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
    return (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]


def layering(out: Path, seq: Path, tolerance: float = 2.0) -> float:
    """Map wall area near the truth / true wall area near the map (Sim(3) from the trajectory)."""
    gi, gp = tum.read(seq / "poses.txt")
    ei, ep = tum.read(out / "trajectory.txt")
    gt = {int(i): T for i, T in zip(gi, gp)}
    common = [(T[:3, 3], gt[int(i)][:3, 3]) for i, T in zip(ei, ep) if int(i) in gt]
    s, R, t = umeyama_sim3(np.array([c[0] for c in common]), np.array([c[1] for c in common]))
    gv, gtri = read_mesh(seq / "mesh.ply")
    rv, rtri = read_mesh(out / "mesh.ply")
    rv = (s * (R @ rv.T)).T + t
    rng = np.random.default_rng(0)
    per = 4.0  # samples per mm^2
    map_pts = area_samples(rv, rtri, per, rng)
    true_pts = area_samples(gv, gtri, per, rng)
    near_map = (distances_to_mesh(gv, gtri, map_pts) <= tolerance).sum()
    near_true = (distances_to_mesh(rv, rtri, true_pts) <= tolerance).sum()
    return float(near_map / max(1, near_true))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clip", default="data/phantom/test/seed-3000")
    p.add_argument("--back-mm", type=float, default=30.0)
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--out", default="out/revisit")
    p.add_argument("--load", type=int, default=0, help="busy processes beside the server while it streams")
    p.add_argument(
        "--repeat", type=int, default=1, help="stream the turned-back clip this many times (run-to-run spread)"
    )
    args = p.parse_args()
    src, out = Path(args.clip), Path(args.out)
    _, poses = tum.read(src / "poses.txt")
    order, a, b = turn_back_order(np.array([T[:3, 3] for T in poses]), args.back_mm)
    back = out / f"{src.name}-back"
    write_reordered(src, back, order)
    print(
        f"{src}: forward to frame {a}, back to frame {b} ({args.back_mm:g} "
        f"mm of path), forward to {len(poses) - 1}: {len(order)} frames",
        flush=True,
    )
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [str(BIN / "colde-serve"), "--port", str(port), "--log-level", "warning"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    rows, load = [], []
    try:
        client = ColdeClient(url)
        client.wait_until_up()
        load = busy_processes(args.load, seconds=120)
        if args.load:
            print(f"load: {args.load} busy processes beside the server", flush=True)
        from colde_core.readers import open_sequence

        for clip, run in [(src, 0)] + [(back, k) for k in range(args.repeat)]:
            live_out = out / "live" / (clip.name + (f"-run{run}" if run else ""))
            s = stream_live(client, url, open_sequence(clip), args.fps, True, live_out)
            rows.append((clip, "live", live_out, s))
    finally:
        for busy in load:
            busy.kill()
        proc.terminate()
        proc.wait(timeout=60)
    for clip in (src, back):
        off_out = out / "offline" / clip.name
        offline(clip, off_out, None, [])
        rows.append((clip, "offline", off_out, None))
    print(
        "\n| clip | map | run | accuracy mm | completeness | 1 cm^2 recall "
        "/ precision | coverage shown / true | layering | live p95 ms, "
        "dropped | placed by the map, passed over |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    result = []
    for clip, kind, o, s in sorted(rows, key=lambda r: (r[1], str(r[0]), str(r[2]))):
        sc = scores(evaluate_reconstruction(o, clip))
        lay = layering(o, clip)
        h = sc["holes_1cm2"]
        cov = sc["coverage"]
        speed = f"{s['latency_ms']['p95']:.1f}, {s['dropped']}/{s['frames']}" if s else "-"
        refiner = (s.get("refiner") or {}) if s else {}
        placed = f"{refiner.get('placed_by_map', '-')}, {refiner.get('passed_over', '-')}" if s else "-"
        print(
            f"| {clip.name} | {kind} | {o.name} | {sc['accuracy_mm']:.3f} | {100 * sc['completeness']:.1f}% "
            f"| {h[0]:.2f} ({h[2]}/{h[3]}) / {h[1]:.2f} ({h[4]}/{h[5]}) | "
            f"{100 * cov[0]:.1f}% / {100 * cov[1]:.1f}% | {lay:.2f} | {speed} | {placed} |",
            flush=True,
        )
        result.append({"clip": str(clip), "map": kind, "out": str(o), **sc, "layering": lay})
    (out / "revisit.json").write_text(json.dumps(result, indent=2, default=str))


if __name__ == "__main__":
    main()
