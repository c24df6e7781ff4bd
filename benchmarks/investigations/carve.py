"""The free-space grid's carving cost per view (``fusion.freespace.FreeSpace.carve``), with and
without the beams between the decimated rays (``holes.ray_fill``).

    .venv/bin/python benchmarks/investigations/carve.py [--seq data/phantom/hard-tune/seed-5106] [--every 2]

Carves a sequence's true depth (every ``--every``-th frame, decimated to every
``holes.ray_stride``-th pixel as the map hands it over) at its true poses, in one process, as the
mesher does; prints the median and p95 milliseconds a view, the samples a view and how much of
the grid ended free.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from colde_core.readers import open_sequence
from fusion.config import HoleConfig, VolumeConfig
from fusion.freespace import FREE, FreeSpace


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seq", default="data/phantom/hard-tune/seed-5106")
    p.add_argument("--every", type=int, default=2)
    args = p.parse_args()
    seq = open_sequence(args.seq)
    holes, volume = HoleConfig(), VolumeConfig()
    first = seq[0].depth_mm
    scale = float(np.median(first[first > 0]))
    n = holes.ray_stride
    K = seq.intrinsics.K.copy()
    K[:2] /= n
    views = [
        (f.T_world_cam, f.depth_mm[::n, ::n].astype(np.float32))
        for f in (seq[i] for i in range(0, len(seq), args.every))
    ]
    print(
        f"{args.seq}: {len(views)} views of {views[0][1].shape[1]} x {views[0][1].shape[0]} "
        f"rays, depth scale {scale:.1f} mm, "
        f"cell {holes.space_cell_rel * scale:.2f} mm, carved to {volume.depth_max(scale, 1.0):.0f} mm"
    )
    for fill in (0, 1, 2, 4, 8):
        space = FreeSpace(holes.space_cell_rel * scale, volume.depth_max(scale, 1.0), fill=fill)
        ms = []
        for T, depth in views:
            t0 = time.perf_counter()
            space.carve(T, depth, K)
            ms.append(1000 * (time.perf_counter() - t0))
        print(
            f"ray_fill {fill}: {np.median(ms):6.1f} ms a view (p95 {np.percentile(ms, 95):.1f}); "
            f"{int((space.grid == FREE).sum())} cells free of {space.grid.size}"
        )


if __name__ == "__main__":
    main()
