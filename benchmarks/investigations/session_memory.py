"""What a session costs in memory, and whether a deleted session gives it back.

    .venv/bin/python benchmarks/investigations/session_memory.py [--cycles 50] [--frames 10] [--clip
        data/phantom/test/seed-3000]

Starts a real ``colde-serve`` (the shipped model) on a free loopback port, then:
1. the idle cost: the server's resident memory (the process and its children: the mesher
   processes) before and after creating one session that receives no frame;
2. ``--cycles`` times: create a session, stream ``--frames`` frames of the clip, send ``end``,
   DELETE it; the RSS after each cycle, and the last cycle's against the first (the issue's bar:
   within 10%).
Prints a table and writes it as JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import httpx
import psutil
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "server"))

from serving import AUTH, Server  # noqa: E402  (the tests' real-subprocess server)

from colde_core.camera import camera_to_json  # noqa: E402
from colde_core.readers import open_sequence  # noqa: E402


def rss_mb(pid: int) -> float:
    proc = psutil.Process(pid)
    total = proc.memory_info().rss
    for child in proc.children(recursive=True):
        try:
            total += child.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total / 2**20


def settle(pid: int, seconds: float = 2.0) -> float:
    time.sleep(seconds)
    return rss_mb(pid)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=50)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--clip", default=str(ROOT / "data" / "phantom" / "test" / "seed-3000"))
    p.add_argument("--model", default=str(ROOT / "models" / "colde-phantom"))
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    seq = open_sequence(args.clip)
    frames = [
        cv2.imencode(".jpg", cv2.cvtColor(seq.rgb(i), cv2.COLOR_RGB2BGR))[1].tobytes() for i in range(args.frames)
    ]
    camera = camera_to_json(seq.intrinsics)
    data = Path("out/session_memory")
    data.mkdir(parents=True, exist_ok=True)
    server = Server(args.model, data)
    try:
        pid = server.proc.pid
        base = settle(pid)
        sid = httpx.post(server.url + "/v1/sessions", json={"camera": camera}, headers=AUTH).json()["session_id"]
        idle = settle(pid, 4.0)
        httpx.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH)
        after_idle = settle(pid)
        print(
            f"server alone {base:.0f} MB; with one idle session {idle:.0f} "
            f"MB (+{idle - base:.0f} MB); after its DELETE {after_idle:.0f} "
            "MB"
        )
        rows = []
        t0 = time.perf_counter()
        for cycle in range(1, args.cycles + 1):
            sid = httpx.post(server.url + "/v1/sessions", json={"camera": camera}, headers=AUTH).json()["session_id"]
            with connect(
                server.url.replace("http", "ws") + f"/v1/sessions/{sid}/stream", additional_headers=AUTH
            ) as ws:
                for f in frames:
                    ws.send(f)
                ws.send(json.dumps({"type": "end"}))
                while json.loads(ws.recv(timeout=120))["type"] != "end":
                    pass
            assert httpx.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH).status_code == 204
            rows.append(settle(pid, 1.0))
            if cycle == 1 or cycle % 10 == 0:
                print(f"cycle {cycle:3d}: {rows[-1]:.0f} MB ({time.perf_counter() - t0:.0f} s)", flush=True)
        first, last = rows[0], rows[-1]
        print(
            f"after cycle 1 {first:.0f} MB, after cycle {len(rows)} {last:.0f} "
            f"MB: {100 * (last - first) / first:+.1f}% (bar: within 10%); "
            f"peak {max(rows):.0f} MB"
        )
        if args.json:
            Path(args.json).write_text(
                json.dumps(
                    {
                        "base_mb": base,
                        "idle_session_mb": idle - base,
                        "after_idle_delete_mb": after_idle,
                        "cycles_mb": rows,
                    },
                    indent=2,
                )
            )
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
