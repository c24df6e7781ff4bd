"""K concurrent phantom streams at 20 fps against a real colde-serve on loopback.

    .venv/bin/python benchmarks/stream_load.py [--k 1 2 4] [--seconds 60] [--model DIR] [--clip SEQ] [--verbose]

For each K a fresh server is started; K clients stream the clip (forward, then backward, and so on) at 20 fps for the
given time; printed per K: p50 / p95 / p99 frame latency (receive to answer, processed
frames), the drop rate, and peak memory of the server with its mesher processes (sampled).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from report import ranges  # benchmarks/report.py, beside this script

from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence
from server.client import ColdeClient, encode_frames

BIN = Path(sys.executable).parent


def pingpong(i: int, n: int) -> int:
    """Frame i of the clip played forward, then backward, and so on: a scope going back over the
    same colon. (Looping would teleport the camera to the start, which loses tracking on purpose.)"""
    j = i % (2 * n - 2)
    return j if j < n else 2 * n - 2 - j


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tree_rss_mib(pid: int) -> float:
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in open(f"/proc/{p}/status"):
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
            for t in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in open(f"/proc/{p}/task/{t}/children").read().split()]
        except OSError:
            continue
    return total / 1024


DOWNLOADER = """
import signal, sys, time, httpx
count = 0
signal.signal(signal.SIGTERM, lambda *a: (print(count, flush=True), sys.exit(0)))
end = time.monotonic() + {seconds}
with httpx.Client(base_url="{url}", timeout=60) as http:
    while time.monotonic() < end:
        http.get("/v1/sessions/{sid}/mesh", params={{"format": "{fmt}"}}).raise_for_status()
        count += 1
print(count, flush=True)
"""
"""A client process that downloads a session's mesh in a loop (``--download``), printing how often."""


def run_k(
    k: int,
    seconds: float,
    fps: float,
    frames: list[bytes],
    camera: dict,
    model: str | None,
    download: str | None = None,
) -> dict:
    """K streams for ``seconds``; with ``download`` (a mesh format) a further client downloads another
    session's mesh in that format in a loop all the while."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = [str(BIN / "colde-serve"), "--port", str(port), "--max-sessions", str(k + 1), "--log-level", "warning"] + (
        ["--model", model] if model else []
    )
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client = ColdeClient(url)
        health = client.wait_until_up()
        peak = [0.0]
        stop = threading.Event()

        def sample():
            while not stop.is_set():
                peak[0] = max(peak[0], tree_rss_mib(proc.pid))
                time.sleep(0.5)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        n = int(seconds * fps)
        clip = [frames[pingpong(i, len(frames))] for i in range(n)]
        sids = [client.create_session(camera)["session_id"] for _ in range(k)]
        results: list[list[dict]] = [[] for _ in range(k)]
        downloads = [0]
        downloader = None
        if download:  # another session with a mesh, downloaded in a loop by a client of its own
            other = client.create_session(camera)["session_id"]
            asyncio.run(client.stream(other, frames[:40], fps=0))
            code = DOWNLOADER.format(url=url, sid=other, fmt=download, seconds=seconds + 5)
            downloader = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)

        async def all_streams():
            await asyncio.gather(
                *(
                    client.stream(
                        sid,
                        clip,
                        fps=fps,
                        on_message=(lambda m, j=j: results[j].append(m) if m["type"] == "frame" else None),
                    )
                    for j, sid in enumerate(sids)
                )
            )

        t0 = time.perf_counter()
        asyncio.run(all_streams())
        wall = time.perf_counter() - t0
        if downloader is not None:
            downloader.terminate()
            downloads[0] = int((downloader.communicate(timeout=30)[0] or "0").split()[-1])
        stop.set()
        sampler.join()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return summary(results, health, k, n, wall, peak[0], downloads[0])


def summary(results: list[list[dict]], health: dict, k: int, n: int, wall: float, peak: float, downloads: int) -> dict:
    """One K's figures: latency percentiles of the processed frames, drops, losses, memory."""
    msgs = [m for r in results for m in r]
    lat = np.array([m["latency_ms"] for m in msgs if m["status"] in ("tracked", "lost")])
    dropped = sum(m["status"] == "dropped" for m in msgs)
    return {
        "runtime": f"{health['providers'][0]}, {health.get('inference_precision', health.get('precision'))}",
        "model": health["model"],
        "k": k,
        "downloads": downloads,
        "tracked": sum(m["status"] == "tracked" for m in msgs),
        "frames_sent": n * k,
        "answered": len(msgs),
        "wall_s": wall,
        "p50_ms": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "p95_ms": float(np.percentile(lat, 95)) if len(lat) else float("nan"),
        "p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "drop_rate": dropped / max(1, len(msgs)),
        "lost_rate": sum(m["status"] == "lost" for m in msgs) / max(1, len(msgs)),
        "peak_mib": peak,
        "dropped_at": [ranges(sorted(m["index"] for m in r if m["status"] == "dropped")) for r in results],
        "slowest": [
            sorted(
                (
                    {"index": m["index"], "latency_ms": m["latency_ms"], "stages_ms": m.get("stages_ms", {})}
                    for m in r
                    if "latency_ms" in m
                ),
                key=lambda x: -x["latency_ms"],
            )[:5]
            for r in results
        ],
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--k", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--model", help="model folder (default: the server's, the shipped model)")
    p.add_argument("--clip", default="data/phantom/test/seed-3000", help="sequence to stream (played forward and back)")
    p.add_argument("--json")
    p.add_argument(
        "--download",
        choices=["ply", "obj", "glb"],
        help="also run each K with a client downloading another session's mesh in this format in a loop",
    )
    p.add_argument(
        "--verbose", action="store_true", help="per stream: the dropped frames and the slowest frames' stages"
    )
    args = p.parse_args()
    seq = open_sequence(args.clip)
    frames = list(encode_frames(seq))
    camera = camera_to_json(seq.intrinsics)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} "
        f"cores; clip {args.clip} ({seq.intrinsics.width} x {seq.intrinsics.height}, "
        f"JPEG q90), {args.fps:g} fps for {args.seconds:g} s per stream"
    )
    print("  K   sent  answered  tracked   p50 ms   p95 ms   p99 ms   dropped   lost   peak MiB   downloads")
    rows = []
    for k in args.k:
        for download in (None, args.download) if args.download else (None,):
            r = run_k(k, args.seconds, args.fps, frames, camera, args.model, download)
            rows.append(r)
            if len(rows) == 1:
                print(f"  (server: model {r['model']}, runtime {r['runtime']})")
            print(
                f"{r['k']:>3} {r['frames_sent']:>6} {r['answered']:>9} {r['tracked']:>8} {r['p50_ms']:8.1f} "
                f"{r['p95_ms']:8.1f} {r['p99_ms']:8.1f} {100 * r['drop_rate']:8.1f}% "
                f"{100 * r['lost_rate']:5.1f}% {r['peak_mib']:9.0f}   "
                + (f"{r['downloads']} {download.upper()}" if download else "-"),
                flush=True,
            )
        if args.verbose:
            for j, (d, slow) in enumerate(zip(r["dropped_at"], r["slowest"])):
                print(
                    f"      stream {j}: dropped {d or 'none'}; slowest: "
                    + "; ".join(
                        f"#{x['index']} {x['latency_ms']:.0f} ms "
                        f"({', '.join(f'{k} {v:.0f}' for k, v in x['stages_ms'].items() if v >= 5)})"
                        for x in slow[:3]
                    )
                )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
