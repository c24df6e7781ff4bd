"""Screenshots of the live viewer mid-stream for docs/ (headless Debian Chromium).

    .venv/bin/python scripts/viewer_screenshots.py [--model models/colde-phantom] [--clip data/phantom/test/seed-3000]

Starts colde-serve on a free port, streams the clip at 20 fps, and photographs the page once
the mesh and holes are there (docs/viewer.png); then jumps to another colon so tracking is
lost and photographs the banner (docs/viewer-lost.png).
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence
from server.client import ColdeClient, encode_frames

BIN = Path(sys.executable).parent


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--clip", default="data/phantom/test/seed-3000")
    p.add_argument("--jump", default="data/phantom/test/seed-3001", help="another colon, to lose tracking")
    p.add_argument("--out", default="docs")
    args = p.parse_args()
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [str(BIN / "colde-serve"), "--model", args.model, "--port", str(port), "--log-level", "warning"]
    )
    try:
        client = ColdeClient(url)
        client.wait_until_up()
        a, b = open_sequence(args.clip), open_sequence(args.jump)
        sid = client.create_session(camera_to_json(a.intrinsics))["session_id"]
        frames = list(encode_frames(a))
        jump = list(encode_frames(b))[:40]
        sent = threading.Event()
        threading.Thread(
            target=lambda: (asyncio.run(client.stream(sid, frames + jump, fps=20, end=False)), sent.set()), daemon=True
        ).start()
        chromium = shutil.which("chromium") or "/usr/bin/chromium"
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=chromium, args=["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]
            )
            page = browser.new_page(viewport={"width": 1500, "height": 860})
            page.goto(url + "/")
            shot = False
            deadline = time.time() + 300
            while time.time() < deadline:
                time.sleep(0.5)
                received = client.state(sid)["frames"]["received"]
                if not shot and received >= int(0.85 * len(frames)) and page.locator("#holes li").count() > 0:
                    page.screenshot(path=f"{args.out}/viewer.png")
                    print(f"{args.out}/viewer.png at frame {received}")
                    shot = True
                banner = page.locator("#banner")
                if shot and received > len(frames) and banner.is_visible() and "LOST" in banner.inner_text():
                    time.sleep(0.5)
                    page.screenshot(path=f"{args.out}/viewer-lost.png")
                    print(f"{args.out}/viewer-lost.png at frame {received}")
                    break
                if sent.is_set() and received >= len(frames) + len(jump) and shot:
                    print("tracking was never lost after the jump: no lost screenshot")
                    break
            browser.close()
    finally:
        server.terminate()
        server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
