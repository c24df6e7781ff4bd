"""The live reconstruction outside the server, for its memory: Open3D's thread count as the one knob.

    .venv/bin/python benchmarks/pipeline_memory.py FRAMES OPEN3D_THREADS

Test colon 3000 played back and forth as JPEG frames at 20 fps through the service's two-thread
``FramePipeline`` (decode + ``Reconstruction.prepare`` | ``Reconstruction.fuse``), deferred (the
refiner behind the answers) with the mesher process, ``o3d.utility.set_max_threads(OPEN3D_THREADS)``
as ``colde-serve --fusion-threads`` sets it; every 300 frames this process's memory and the map's
voxel blocks. Findings in docs/service.md (memory over 5000 frames).
"""
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def main():
    from colde_core.readers import open_sequence
    from colde_core.inference import ModelFolder
    from colde_core.types import Frame
    from fusion.cli import default_model_path
    from fusion.config import ReconConfig, live_config
    from fusion.reconstruction import Reconstruction
    from fusion.pipeline import FramePipeline
    from stream_load import pingpong  # benchmarks/ (the scripts run from this folder)
    from server.client import encode_frames
    seq = open_sequence(Path(__file__).resolve().parents[1] / "data" / "phantom" / "test" / "seed-3000")
    frames = list(encode_frames(seq))
    import open3d as o3d

    o3d.utility.set_max_threads(int(sys.argv[2]))
    model = ModelFolder(default_model_path())
    recon = Reconstruction(seq.intrinsics, live_config(ReconConfig()), model=model, background=True)
    def rss(): return int(open("/proc/self/status").read().split("VmRSS:")[1].split()[0]) // 1024
    def prepare(item):
        bgr = cv2.imdecode(np.frombuffer(item.data, np.uint8), cv2.IMREAD_COLOR)
        return recon.prepare(Frame(item.index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    def fuse(item, p):
        recon.fuse(p)
    pipe = FramePipeline(prepare, fuse, lambda item: None)
    t0 = time.perf_counter()
    N = int(sys.argv[1])
    print(f"{N} frames, Open3D threads {sys.argv[2]}")
    for i in range(N):
        pipe.submit(i, frames[pingpong(i, len(frames))])
        wait = t0 + (i + 1) / 20 - time.perf_counter()
        if wait > 0: time.sleep(wait)
        if i % 300 == 0:
            print(f"  frame {i}: RSS {rss()} MiB, {sum(v.blocks for v in recon.volumes)} voxel blocks", flush=True)
    pipe.drain(); recon.close()
if __name__ == "__main__":
    main()
