"""The live viewer in headless Chromium (Debian's package) against a running server while a
phantom clip streams: what a person would see."""

import os
import shutil
import threading
import time
from pathlib import Path

import httpx
import pytest
from serving import AUTH, TOKEN, Server

from colde_core.camera import camera_to_json
from colde_core.phantom import PhantomConfig, simulate
from colde_core.readers import open_sequence
from server.client import ColdeClient, encode_frames

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="needs Debian's chromium (scripts/install.sh dev installs it)"
)
SHIPPED = Path(__file__).resolve().parents[2] / "models" / "colde-phantom"
MODEL = Path(os.environ.get("COLDE_TEST_MODEL", SHIPPED))

CANVAS_SPREAD = """() => {
  const c = document.getElementById('canvas');
  const off = document.createElement('canvas');
  off.width = 64; off.height = 48;
  const g = off.getContext('2d');
  g.drawImage(c, 0, 0, 64, 48);
  const d = g.getImageData(0, 0, 64, 48).data;
  let lo = 255, hi = 0;
  for (let i = 0; i < d.length; i += 4) { const v = d[i] + d[i + 1] + d[i + 2]; lo = Math.min(lo, v); hi = Math.max(hi, v); }
  return hi - lo;
}"""


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    a, b = root / "a", root / "b"
    simulate(PhantomConfig(seed=3000, frames=140, width=160, height=128), a, progress=False)
    simulate(PhantomConfig(seed=3001, frames=40, width=160, height=128), b, progress=False)
    return open_sequence(a), open_sequence(b)


def test_viewer_shows_mesh_holes_coverage_and_lost_banner(clips, tmp_path):
    from playwright.sync_api import sync_playwright

    a, b = clips
    (tmp_path / "data").mkdir()
    server = Server(MODEL, tmp_path / "data", queue_frames=64)
    try:
        client = ColdeClient(server.url, TOKEN)
        sid = client.create_session(camera_to_json(a.intrinsics))["session_id"]
        frames_a = list(encode_frames(a))
        # a jump into another colon mid-stream: the tracker must say lost
        frames_b = list(encode_frames(b))
        done = threading.Event()

        def stream():
            import asyncio

            asyncio.run(client.stream(sid, frames_a + frames_b, fps=10, end=False))
            done.set()

        sender = threading.Thread(target=stream, daemon=True)
        sender.start()
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM, args=["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]
            )
            page = browser.new_page(viewport={"width": 1400, "height": 850})
            page.goto(f"{server.url}/?token={TOKEN}")
            coverage, spreads, holes_seen, banner_seen = [], [], 0, False
            deadline = time.time() + 240
            # the stream's end is not the test's: a slow machine maps its last frames after it
            while time.time() < deadline and not (
                done.is_set() and banner_seen and max(coverage, default=0) >= 20 and holes_seen >= 1
            ):
                time.sleep(0.5)
                text = page.inner_text("#coverage-text")  # a dash until the path is long enough to judge
                coverage.append(0 if text == "\u2014" else int(text.rstrip("%")))
                spreads.append(page.evaluate(CANVAS_SPREAD))
                holes_seen = max(holes_seen, page.locator("#holes li").count())
                banner = page.locator("#banner")
                if banner.is_visible() and "TRACKING LOST" in banner.inner_text():
                    banner_seen = True
                    page.screenshot(path=str(tmp_path / "lost.png"))
            with page.expect_popup() as opened:  # the withdrawal report, from the viewer's button
                page.click("#report")
            report = opened.value
            report.wait_for_selector("#holes", timeout=60000)
            report_sections = [s for s in ("summary", "coverage", "holes", "map") if report.locator(f"#{s}").count()]
            browser.close()
        state = httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
    finally:
        server.stop()
    assert max(spreads) > 60, "the 3D canvas stayed blank"
    assert coverage[0] <= 5 and max(coverage) >= 20, f"coverage did not rise: {coverage[:3]} ... {coverage[-3:]}"
    assert holes_seen >= 1, "the hole list never filled"
    assert banner_seen, f"no lost-tracking banner (server counts {state['frames']})"
    assert report_sections == ["summary", "coverage", "holes", "map"]
