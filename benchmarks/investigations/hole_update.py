"""What one mesh-and-holes update costs at frame N of a long run, measured alone.

    .venv/bin/python benchmarks/investigations/hole_update.py [--frames 5000] [--profile]

A ground-truth phantom run (seed 4000, 288 x 224) is fused for ``--frames`` frames with the mesher
in this process (updates every 250 frames, so the mirror grows as it does in a stream); then,
three times, 20 more frames (one second of video at 20 fps) are fused and one update is made, its
CPU time (``time.process_time``) and its stages printed. ``recon_stages.py`` runs the same work
with the mesher in its own niced process beside a faster-than-real-time frame path, where the
update's wall time also counts the time it waited for a core.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from dataclasses import replace

from colde_core.phantom.simulate import PhantomConfig, build_phantom
from fusion.config import ReconConfig
from fusion.reconstruction import Reconstruction


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--profile", action="store_true", help="print the last update's cProfile")
    args = p.parse_args()
    n = args.frames
    phantom = build_phantom(PhantomConfig(seed=4000, frames=n + 60))
    rc = ReconConfig(depth_source="gt", pose_source="gt")
    rc = replace(rc, holes=replace(rc.holes, interval_s=1e9))  # updates only where this script asks
    t0 = time.perf_counter()
    with Reconstruction(phantom.intrinsics, rc, background=False) as recon:
        for i in range(n):
            recon.step(phantom.render_frame(i)[0])
            if i % 250 == 249:
                recon.finish()
            if (i + 1) % 1000 == 0:
                print(f"  frame {i + 1}: {time.perf_counter() - t0:.0f} s", flush=True)
        for rep in range(3):
            for i in range(n + 20 * rep, n + 20 * (rep + 1)):
                recon.step(phantom.render_frame(i)[0])
            prof = cProfile.Profile() if args.profile and rep == 2 else None
            t = time.process_time()
            if prof:
                prof.enable()
            u = recon.finish()
            if prof:
                prof.disable()
            cpu = time.process_time() - t
            stages = ", ".join(f"{k} {v:.0f} ms" for k, v in u.timings_ms.items())
            print(
                f"update at frame {n + 20 * (rep + 1)}: {cpu:.2f} s CPU ({stages}); "
                f"{len(u.triangles)} triangles, {len(u.report.holes)} holes",
                flush=True,
            )
        if args.profile:
            pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
