"""Where the frame process's memory grows on a long stream: a real server in this process, parts switched off.

    .venv/bin/python benchmarks/investigations/server_memory.py [full|nosubmit] [--frames 2400] [--clip
        data/phantom/test/seed-3000]

uvicorn serves ``server.app`` on loopback in a thread of this process; a client process streams
the clip back and forth at 20 fps (``server.client``); every 15 s this process's resident memory is
printed. ``nosubmit`` receives every frame over the websocket and never processes it (the
session's public ``submit`` replaced), to tell the websocket layer from the session's processing.
Findings in ``docs/service.md`` (memory over 5000 frames).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

CLIENT = """
import asyncio, sys
sys.path.insert(0, {bench!r})
from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence
from server.client import ColdeClient, encode_frames
from stream_load import pingpong
seq = open_sequence({clip!r})
frames = list(encode_frames(seq))
client = ColdeClient("http://127.0.0.1:{port}")
client.wait_until_up()
sid = client.create_session(camera_to_json(seq.intrinsics))["session_id"]
asyncio.run(client.stream(sid, [frames[pingpong(i, len(frames))] for i in range({n})], fps=20, end=False))
"""


def rss_mib() -> int:
    return int(Path("/proc/self/status").read_text().split("VmRSS:")[1].split()[0]) // 1024


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", nargs="?", default="full", choices=("full", "nosubmit"))
    p.add_argument("--frames", type=int, default=2400)
    p.add_argument("--clip", default="data/phantom/test/seed-3000")
    args = p.parse_args()
    import uvicorn
    from stream_load import free_port  # benchmarks/ (the scripts run from this folder)

    import server.session as S
    from server.app import create_app
    from server.settings import Settings

    if args.mode == "nosubmit":
        S.Session.submit = lambda self, data: None
    port = free_port()
    settings = Settings.from_env(port=port, log_level="warning")
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(settings),
            host="127.0.0.1",
            port=port,
            log_level="warning",
            ws_max_size=settings.max_frame_bytes * 2 + 1024,
        )
    )
    threading.Thread(target=server.run, daemon=True).start()
    code = CLIENT.format(
        bench=str(Path(__file__).resolve().parents[1]), clip=str(Path(args.clip).resolve()), port=port, n=args.frames
    )
    client = subprocess.Popen([sys.executable, "-c", code])
    t0 = time.time()
    print(f"mode {args.mode}: {args.frames} frames of {args.clip} at 20 fps")
    # the stream lasts frames / 20 s (plus the client's start); with nosubmit it would wait for answers forever
    while client.poll() is None and time.time() - t0 < args.frames / 20 + 30:
        time.sleep(15)
        print(f"  {time.time() - t0:4.0f} s  RSS {rss_mib()} MiB", flush=True)
    client.kill()
    server.should_exit = True


if __name__ == "__main__":
    main()
