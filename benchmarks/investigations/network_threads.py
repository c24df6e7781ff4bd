"""The networks' time on this CPU by thread count, and PoseNet's while the depth network runs on
another thread (OpenVINO's CPU pinning on and off): what a frame costs the live path.

    .venv/bin/python benchmarks/investigations/network_threads.py [--model models/colde-phantom] [--runs 30]

Prints the CPU (family, model, vector extensions), then the median ms of the depth network (without
its normal decoder, as the map runs it) and PoseNet at 1 and 2 threads, then PoseNet alone and
beside a thread running the depth network, each compiled for one thread, pinned and not.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/
from bench import cpu_name  # noqa: E402

from colde_core.inference import ModelFolder  # noqa: E402


def median_ms(f, runs: int) -> float:
    for _ in range(5):
        f()
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return 1000 * float(np.median(t))


def compiled(path: Path, pin: bool, only: str | None = None):
    """One network compiled for one thread, pinned or not; its infer request and a feed."""
    import openvino as ov

    core = ov.Core()
    model = core.read_model(str(path))
    if only:
        model = ov.Model([o for o in model.outputs if only in o.get_names()], model.get_parameters(), only)
    model.reshape({i.get_any_name(): [1, *[d.get_length() for d in i.get_partial_shape()[1:]]] for i in model.inputs})
    net = core.compile_model(
        model, "CPU", {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": 1, "ENABLE_CPU_PINNING": pin}
    )
    x = np.random.default_rng(0).random((1, 3, 128, 160), dtype=np.float32)
    return net.create_infer_request(), {i.get_any_name(): x for i in net.inputs}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--runs", type=int, default=30)
    args = p.parse_args()
    print(f"machine: {cpu_name()}")
    rgb = np.random.default_rng(0).integers(0, 255, (224, 288, 3), dtype=np.uint8)
    for threads in (1, 2):
        m = ModelFolder(args.model, threads=threads, normals=False)
        depth = median_ms(lambda: m.predict(rgb, normals=False), args.runs)
        pose = median_ms(lambda: m.predict_pose(rgb, rgb), args.runs)
        print(
            f"{m.providers[0]} {m.runtime_precision}, {threads} thread(s): depth {depth:.1f} ms, PoseNet {pose:.1f} ms"
        )
    for pin in (True, False):
        depth_req, depth_feed = compiled(Path(args.model) / "depth_normal.onnx", pin, "depth")
        pose_req, pose_feed = compiled(Path(args.model) / "pose.onnx", pin)
        alone = median_ms(lambda: pose_req.infer(pose_feed), args.runs)
        stop = threading.Event()
        busy = threading.Thread(target=lambda: [depth_req.infer(depth_feed) for _ in iter(stop.is_set, True)])
        busy.start()
        beside = median_ms(lambda: pose_req.infer(pose_feed), args.runs)
        stop.set()
        busy.join()
        print(
            f"pinning {'on ' if pin else 'off'}: PoseNet alone {alone:.1f} ms, beside the depth network {beside:.1f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
