"""The withdrawal report of a real session: a phantom colon streamed to colde-serve with the
shipped model, the report read during the stream, after it, in Chromium, and after a restart."""

import asyncio
import json
import os
import shutil
import time
from pathlib import Path

import httpx
import jsonschema
import numpy as np
import pytest
from serving import AUTH, TOKEN, Server

from colde_core import tum
from colde_core.camera import camera_to_json
from colde_core.phantom import PhantomConfig, simulate
from colde_core.readers import open_sequence
from fusion.evaluate import evaluate_reconstruction, outline_overlaps
from server.client import ColdeClient, encode_frames, save_results

ROOT = Path(__file__).resolve().parents[2]
MODEL = Path(os.environ.get("COLDE_TEST_MODEL", ROOT / "models" / "colde-phantom"))
SCHEMA = json.loads((ROOT / "docs" / "report.schema.json").read_text())
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FPS = 20.0
SECTIONS = ("summary", "coverage", "speed", "holes", "map", "spans", "model", "trust")


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "colon"
    simulate(PhantomConfig(seed=3000, frames=140, width=160, height=128), out, progress=False)
    return out


def report_json(server, sid, timeout=60, **params):
    """The report's JSON once the session answers it (a restored one says 503 while rebuilding)."""
    deadline = time.time() + timeout
    while True:
        r = httpx.get(f"{server.url}/v1/sessions/{sid}/report.json", headers=AUTH, params=params, timeout=30)
        if r.status_code != 503 or time.time() > deadline:
            return r
        time.sleep(0.5)


def sent_at(frames, times: list[float]):
    """The frames, each one's send time appended to ``times`` once the client has sent it (the
    client asks for the next frame right after sending one)."""
    for data in frames:
        yield data
        times.append(time.perf_counter())


def trajectory_speed(path: Path, mm_per_unit: float, sent: list[float]) -> float:
    """The trajectory's mean speed over one-second windows of the frames' send times (``sent``, by
    frame index; the report times frames by their arrival), mm/s."""
    frames, poses = tum.read(path)
    t = np.asarray(sent)[np.asarray(frames, np.int64)] - sent[0]
    p = np.array([T[:3, 3] for T in poses]) * mm_per_unit
    speeds = []
    for b in range(int(t[-1]) + 1):
        k = np.flatnonzero((t >= b) & (t < b + 1))
        if len(k) >= 2 and t[k[-1]] > t[k[0]]:
            speeds.append(np.linalg.norm(p[k[-1]] - p[k[0]]) / (t[k[-1]] - t[k[0]]))
    return float(np.mean(speeds))


def test_the_report_names_every_hole_where_the_wall_was_missed_and_survives_a_restart(clip, tmp_path):
    seq = open_sequence(clip)
    frames = list(encode_frames(seq))
    (tmp_path / "data").mkdir()
    server = Server(MODEL, tmp_path / "data", queue_frames=64)
    try:
        client = ColdeClient(server.url, TOKEN)
        sid = client.create_session(camera_to_json(seq.intrinsics))["session_id"]
        sent: list[float] = []
        asyncio.run(client.stream(sid, sent_at(frames[:60], sent), fps=FPS, end=False))
        so_far = report_json(server, sid).json()  # during the stream: the report so far
        assert so_far["frames"]["received"] == 60 and 0 < so_far["duration_s"] < 60 / FPS + 1
        asyncio.run(client.stream(sid, sent_at(frames[60:], sent), fps=FPS))
        holes = client.holes(sid)
        report = report_json(server, sid).json()
        jsonschema.validate(report, SCHEMA)
        assert report["frames"]["received"] == len(frames)
        assert [h["id"] for h in report["holes"]] == [h["id"] for h in holes["holes"]] and holes["holes"]
        # each hole the evaluation finds on true unsurveyed wall is outlined on that wall in its picture
        save_results(client, sid, tmp_path / "out")
        detail = evaluate_reconstruction(tmp_path / "out", clip)["holes"]["reported_detail"]
        overlap = {h["id"]: h["overlaps"] for h in outline_overlaps(report, clip)["per_hole"]}
        correct = sorted((d for d in detail if d["correct"]), key=lambda d: -d["area_mm2"])
        outlined = [overlap[d["id"]] for d in correct]
        area = np.array([d["area_mm2"] for d in correct])
        # the largest on it, and most of the wall they name: holes of 20-300 mm^2 on this small clip
        # land on it or beside it from run to run (six runs: 0 to 2 of 1 to 5 of them; the outlined
        # holes held 93-100% of the area), so their count is not asserted here;
        # benchmarks/withdrawal_report.py counts them on the test colons
        assert outlined and outlined[0] and area[np.array(outlined)].sum() >= 0.8 * area.sum(), (detail, overlap)
        assert report["coverage_series"][-1][1] == holes["coverage"]["fraction"]
        mm = report["units"]["mm_per_unit"]
        speeds = [v for _, v in report["speed_series"] if v is not None]
        (tmp_path / "trajectory.txt").write_text(client.trajectory(sid))
        expected = trajectory_speed(tmp_path / "trajectory.txt", mm, sent)
        assert np.mean(speeds) == pytest.approx(expected, rel=0.10), (np.mean(speeds), expected)
        assert report_json(server, sid, speed_limit=0).status_code == 422

        r = httpx.get(f"{server.url}/v1/sessions/{sid}/report", headers=AUTH, timeout=30)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        page_file = tmp_path / "report.html"
        page_file.write_text(r.text)
        if Path(CHROMIUM).exists():
            check_page_in_chromium(page_file, len(report["holes"]), tmp_path / "report.png")

        server.stop()
        server = Server(MODEL, tmp_path / "data", queue_frames=64)  # restored from --data-dir
        again = report_json(server, sid).json()
        jsonschema.validate(again, SCHEMA)
        assert again["frames"] == report["frames"] and again["duration_s"] == report["duration_s"]
        assert again["holes"] and all(h["thumbnail"] for h in again["holes"])
    finally:
        server.stop()


def check_page_in_chromium(page_file: Path, holes: int, screenshot: Path) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1000, "height": 900})
        requests = []
        page.on("request", lambda req: requests.append(req.url))
        page.goto(page_file.as_uri())
        for section in SECTIONS:
            assert page.locator(f"#{section}").is_visible(), f"section {section} not shown"
        loaded = page.evaluate("() => [...document.images].filter((i) => i.naturalWidth > 0).length")
        assert loaded == holes + 1  # every thumbnail and the map
        assert page.locator("#speed svg polyline").count() >= 1 and page.locator("#coverage svg").count() == 1
        page.screenshot(path=str(screenshot), full_page=True)
        browser.close()
    assert [u for u in requests if not u.startswith("file:") and not u.startswith("data:")] == []
