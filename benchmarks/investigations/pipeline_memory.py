"""The live reconstruction outside the server, for its memory: Open3D's thread limit and the
network's threads as the knobs.

    .venv/bin/python benchmarks/investigations/pipeline_memory.py FRAMES OPEN3D_THREADS [--network-threads N]

Test colon 3000 played back and forth as JPEG frames at 20 fps through the service's two-thread
``FramePipeline`` (decode + ``Reconstruction.prepare`` | ``Reconstruction.fuse``), deferred (the
refiner behind the answers) with the mesher process. ``o3d.utility.set_max_threads(OPEN3D_THREADS)``
as ``colde-serve --fusion-threads`` sets it, and the network compiled as the server compiles it
(``ModelFolder(thread_limit=OPEN3D_THREADS)``: OpenVINO, which runs on Open3D's oneTBB, for no more
threads than that limit) or, with ``--network-threads N``, for N threads whatever the limit (0: the
runtime's own choice, as the server did before). Every 300 frames: this process's memory, its
threads and the map's voxel blocks. Findings in docs/service.md (memory over 5000 frames).
"""

import argparse
import time
from pathlib import Path

import cv2
import numpy as np


def main():
    p = argparse.ArgumentParser()
    p.add_argument("frames", type=int)
    p.add_argument("open3d_threads", type=int)
    p.add_argument(
        "--network-threads",
        type=int,
        help="compile the network for this many threads, ignoring the limit (0: the runtime's choice)",
    )
    args = p.parse_args()
    from stream_load import pingpong  # benchmarks/ (the scripts run from this folder)

    from colde_core.inference import ModelFolder
    from colde_core.readers import open_sequence
    from colde_core.types import Frame
    from fusion.cli import default_model_path
    from fusion.config import ReconConfig, live_config
    from fusion.pipeline import FramePipeline
    from fusion.reconstruction import Reconstruction
    from server.client import encode_frames

    seq = open_sequence(Path(__file__).resolve().parents[2] / "data" / "phantom" / "test" / "seed-3000")
    frames = list(encode_frames(seq))
    import open3d as o3d

    o3d.utility.set_max_threads(args.open3d_threads)
    if args.network_threads is None:
        model = ModelFolder(default_model_path(), thread_limit=args.open3d_threads)  # as the server does
    else:
        model = ModelFolder(default_model_path(), threads=args.network_threads or None)
    recon = Reconstruction(seq.intrinsics, live_config(ReconConfig()), model=model, background=True)

    def status(field: str) -> int:
        return int(open("/proc/self/status").read().split(f"{field}:")[1].split()[0])

    def prepare(item):
        bgr = cv2.imdecode(np.frombuffer(item.data, np.uint8), cv2.IMREAD_COLOR)
        return recon.prepare(Frame(item.index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))

    def fuse(item, p):
        recon.fuse(p)

    pipe = FramePipeline(prepare, fuse, lambda item: None)
    t0 = time.perf_counter()
    network = (
        "as the server compiles it"
        if args.network_threads is None
        else f"compiled for {args.network_threads or 'the runtime’s choice of'} threads"
    )
    print(f"{args.frames} frames, Open3D threads {args.open3d_threads}, network {network} ({model.providers[0]})")
    for i in range(args.frames):
        pipe.submit(i, frames[pingpong(i, len(frames))])
        wait = t0 + (i + 1) / 20 - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        if i % 300 == 0:
            print(
                f"  frame {i}: RSS {status('VmRSS') // 1024} MiB, {status('Threads')} "
                f"threads, {sum(v.blocks for v in recon.volumes)} voxel blocks",
                flush=True,
            )
    pipe.drain()
    recon.close()


if __name__ == "__main__":
    main()
