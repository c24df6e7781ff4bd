"""Soak and faults against a real colde-serve on loopback (docs/reliability.md).

    .venv/bin/python benchmarks/investigations/soak.py soak [--k 4] [--minutes 10] [--plot docs/soak.png]
    .venv/bin/python benchmarks/investigations/soak.py kill [--frames 200] [--at 100]
    .venv/bin/python benchmarks/investigations/soak.py slow-reader [--seconds 60]

soak: K streams at 20 fps for the given minutes; per 30-second window the answered frames'
latency p50 / p95 / p99, the dropped share and the server's resident memory (with its mesher
processes), printed and drawn.
kill: one stream with ``--data-dir``; the server is ``kill -9``-ed after frame ``--at`` is
answered and restarted on the same folder; the client reconnects and goes on. Printed: frames
answered before the kill, frames the restored session had, so the frames and seconds of map lost.
slow-reader: a client that sends at 20 fps and never reads; the server's memory over time.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: the user benchmarks it builds on
from stream_load import BIN, free_port, pingpong, tree_rss_mib

from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence
from server.client import ColdeClient, encode_frames


def own_rss_mib(pid: int) -> float:
    """The resident memory of one process (not its children, the mesher processes)."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start(port: int, *flags: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [str(BIN / "colde-serve"), "--port", str(port), "--log-level", "warning", *flags],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ColdeClient(f"http://127.0.0.1:{port}").wait_until_up()
    return proc


def windows(answers: list, samples: list, maps: list, args, n: int, window: float = 30.0) -> list[dict]:
    """Latency, drops and memory per 30 s window of the soak, printed; then the whole run's."""
    rows = []
    print(
        f"{args.k} streams x {args.minutes:g} min at {args.fps:g} fps: "
        f"{len(answers)} answers of {n * args.k} frames sent"
    )
    print(
        "  window s   answered   p50 ms   p95 ms   p99 ms   dropped  "
        " RSS MiB   frame process MiB   blocks   triangles (the first "
        "session)"
    )
    for w0 in np.arange(0, max(t for t, _ in answers) + 1e-9, window):
        inside = [m for t, m in answers if w0 <= t < w0 + window]
        lat = np.array([m["latency_ms"] for m in inside if m["status"] in ("tracked", "lost")])
        rss = [r for t, r in samples if w0 <= t < w0 + window]
        if not inside or not len(lat):
            continue
        row = {
            "t0": float(w0),
            "answered": len(inside),
            "p50": float(np.percentile(lat, 50)),
            "p95": float(np.percentile(lat, 95)),
            "p99": float(np.percentile(lat, 99)),
            "dropped": sum(m["status"] == "dropped" for m in inside) / len(inside),
            "rss": float(max(rss) if rss else np.nan),
        }
        here = [m for m in maps if w0 <= m[0] < w0 + window]
        if here:  # the last sample of the window
            row.update(frame_process=here[-1][1], blocks=here[-1][2], triangles=here[-1][3])
        rows.append(row)
        print(
            f"  {w0:5.0f}-{w0 + window:<5.0f} {row['answered']:8d} {row['p50']:8.1f} "
            f"{row['p95']:8.1f} {row['p99']:8.1f} {100 * row['dropped']:8.1f}% "
            f"{row['rss']:9.0f}"
            + (f" {row['frame_process']:19.0f} {row['blocks']:8d} {row['triangles']:11d}" if here else "")
        )
    lat = np.array([m["latency_ms"] for _, m in answers if m["status"] in ("tracked", "lost")])
    print(
        f"all: p50 {np.percentile(lat, 50):.1f} ms, p95 {np.percentile(lat, 95):.1f} "
        f"ms, p99 {np.percentile(lat, 99):.1f} ms; "
        f"dropped {100 * np.mean([m['status'] == 'dropped' for _, m in answers]):.1f}%; "
        f"RSS first window {rows[0]['rss']:.0f} MiB, last {rows[-1]['rss']:.0f} "
        f"MiB, peak {max(r for _, r in samples):.0f} MiB"
    )
    return rows


def soak(args, frames: list[bytes], camera: dict) -> None:
    port = free_port()
    proc = start(port, "--max-sessions", str(args.k))
    client = ColdeClient(f"http://127.0.0.1:{port}")
    samples: list[tuple[float, float]] = []
    stop = threading.Event()
    t0 = time.perf_counter()

    maps: list[tuple[float, float, int, int]] = []  # (time, the server process's own RSS MiB, voxel blocks, triangles)
    sids: list[str] = []

    def sample():
        while not stop.is_set():
            samples.append((time.perf_counter() - t0, tree_rss_mib(proc.pid)))
            if sids:
                try:
                    mesh = client.state(sids[0])["mesh"]
                    maps.append(
                        (time.perf_counter() - t0, own_rss_mib(proc.pid), mesh.get("blocks", 0), mesh["triangles"])
                    )
                except Exception:  # the session is going away at the end of the run
                    pass
            time.sleep(2.0)

    threading.Thread(target=sample, daemon=True).start()
    n = int(args.minutes * 60 * args.fps)
    clip = [frames[pingpong(i, len(frames))] for i in range(n)]
    answers: list[tuple[float, dict]] = []
    try:
        sids += [client.create_session(camera)["session_id"] for _ in range(args.k)]

        def keep(m):
            if m["type"] == "frame":
                answers.append((time.perf_counter() - t0, m))

        async def run():
            await asyncio.gather(*(client.stream(sid, clip, fps=args.fps, on_message=keep) for sid in sids))

        asyncio.run(run())
    finally:
        stop.set()
        proc.terminate()
        proc.wait(timeout=60)
    rows = windows(answers, samples, maps, args, n)
    if args.plot:
        draw(rows, samples, args.plot, f"{args.k} streams x {args.minutes:g} min at {args.fps:g} fps")
        print(f"picture: {args.plot}")
    if args.json:
        Path(args.json).write_text(json.dumps({"windows": rows, "rss": samples}, indent=2))


def draw(rows: list[dict], samples, path: str, title: str) -> None:
    """Latency percentiles (left) and resident memory (right) over time, drawn with OpenCV."""
    W, H, pad = 900, 360, 60
    img = np.full((H, W, 3), 255, np.uint8)
    half = W // 2
    t_max = max(t for t, _ in samples)

    def panel(x0, series, y_max, label, colours, names):
        cv2.rectangle(img, (x0 + pad, 40), (x0 + half - 20, H - pad), (0, 0, 0), 1)
        for k in range(5):
            y = H - pad - k * (H - pad - 40) / 4
            cv2.putText(
                img,
                f"{y_max * k / 4:.0f}",
                (x0 + 5, int(y) + 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (0, 0, 0),
                1,
                cv2.LINE_AA,
            )
        for pts, c in zip(series, colours):
            xy = [
                (int(x0 + pad + t / t_max * (half - 20 - pad)), int(H - pad - v / y_max * (H - pad - 40)))
                for t, v in pts
            ]
            cv2.polylines(img, [np.array(xy, np.int32)], False, c, 2, cv2.LINE_AA)
        cv2.putText(img, label, (x0 + pad, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for j, (n, c) in enumerate(zip(names, colours)):
            cv2.putText(img, n, (x0 + pad + 10 + 70 * j, 58), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1, cv2.LINE_AA)
        cv2.putText(img, "minutes", (x0 + half // 2, H - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)

    mid = lambda r: r["t0"] + 15
    lat = [[(mid(r), r[k]) for r in rows] for k in ("p50", "p95", "p99")]
    panel(
        0,
        lat,
        max(100.0, 1.1 * max(r["p99"] for r in rows)),
        f"latency ms ({title})",
        [(200, 120, 0), (0, 140, 255), (0, 0, 200)],
        ["p50", "p95", "p99"],
    )
    panel(
        half,
        [samples],
        1.2 * max(r for _, r in samples),
        "server RSS MiB (with mesher processes)",
        [(60, 60, 60)],
        ["RSS"],
    )
    cv2.imwrite(path, img)


def kill(args, frames: list[bytes], camera: dict) -> None:
    data = Path(tempfile.mkdtemp(prefix="colde-kill-"))
    port = free_port()
    proc = start(port, "--data-dir", str(data), "--snapshot-interval", str(args.snapshot))
    client = ColdeClient(f"http://127.0.0.1:{port}")
    sid = client.create_session(camera)["session_id"]
    clip = frames[: args.frames]
    answered = []

    def on(m):
        if m["type"] == "frame":
            answered.append(m)
            if len(answered) == args.at:
                os.kill(proc.pid, signal.SIGKILL)

    try:
        asyncio.run(client.stream(sid, clip[: args.at + 20], fps=args.fps, on_message=on, end=False))
    except Exception as e:  # the connection dies with the server
        print(f"stream ended with the kill: {type(e).__name__}")
    proc.wait()
    before = len(answered)
    t_restart = time.perf_counter()
    proc = start(port, "--data-dir", str(data), "--snapshot-interval", str(args.snapshot))
    restart_s = time.perf_counter() - t_restart
    try:
        state = (
            client.session(sid)
            if hasattr(client, "session")
            else httpx.get(f"http://127.0.0.1:{port}/v1/sessions/{sid}").json()
        )
        kept = state["frames"]["received"]
        rest = clip[kept:]
        end = asyncio.run(client.stream(sid, rest, fps=args.fps))
        final = httpx.get(f"http://127.0.0.1:{port}/v1/sessions/{sid}").json()
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    lost = before - kept
    print(
        f"kill -9 after {before} answered frames; restarted in {restart_s:.1f} s with the session at {kept} frames "
        f"(snapshots every {args.snapshot:g} s): {lost} frames = {lost / args.fps:.1f} s of map lost; "
        f"the client resent from frame {kept} and the session ended with "
        f"{final['frames']['received']} frames, {end.get('holes')} holes"
    )


def slow_reader(args, frames: list[bytes], camera: dict) -> None:
    from websockets.sync.client import connect

    port = free_port()
    proc = start(port)
    try:
        sid = ColdeClient(f"http://127.0.0.1:{port}").create_session(camera)["session_id"]
        ws = connect(f"ws://127.0.0.1:{port}/v1/sessions/{sid}/stream", max_size=None)
        from websockets.exceptions import ConnectionClosed

        t0 = time.perf_counter()
        sent, rows, closed = 0, [(0.0, tree_rss_mib(proc.pid))], None
        while time.perf_counter() - t0 < args.seconds:
            try:
                ws.send(frames[pingpong(sent, len(frames))])
            except ConnectionClosed as e:  # the server stops a client that does not read (keepalive pings unanswered)
                closed = (time.perf_counter() - t0, e)
                break
            sent += 1
            if sent % int(10 * args.fps) == 0:
                rows.append((time.perf_counter() - t0, tree_rss_mib(proc.pid)))
                print(
                    f"  {rows[-1][0]:5.0f} s: {sent} frames sent, none read; server RSS {rows[-1][1]:.0f} MiB",
                    flush=True,
                )
            time.sleep(max(0.0, sent / args.fps - (time.perf_counter() - t0)))
        time.sleep(2.0)
        rows.append((time.perf_counter() - t0, tree_rss_mib(proc.pid)))
        state = httpx.get(f"http://127.0.0.1:{port}/v1/sessions/{sid}").json()
        how = (
            f"the server closed the connection after {closed[0]:.0f} s ({closed[1]})"
            if closed
            else "the connection stayed open"
        )
        print(
            f"slow reader: {sent} frames sent without reading; {how}; the "
            f"session answered {state['frames']['processed']} "
            f"(dropped {state['frames']['dropped']}) and lives on; server "
            f"RSS {rows[0][1]:.0f} -> {max(r for _, r in rows):.0f} (peak) "
            f"-> {rows[-1][1]:.0f} MiB"
        )
        ws.close()
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mode", choices=("soak", "kill", "slow-reader"))
    p.add_argument("--k", type=int, default=4)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--at", type=int, default=100)
    p.add_argument("--snapshot", type=float, default=2.0, help="kill: the server's --snapshot-interval")
    p.add_argument("--clip", default="data/phantom/test/seed-3000")
    p.add_argument("--plot")
    p.add_argument("--json")
    args = p.parse_args()
    seq = open_sequence(args.clip)
    frames = list(encode_frames(seq))
    camera = camera_to_json(seq.intrinsics)
    {"soak": soak, "kill": kill, "slow-reader": slow_reader}[args.mode](args, frames, camera)


if __name__ == "__main__":
    main()
