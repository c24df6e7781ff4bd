"""The live map against the offline map of the same clips, with the live speed beside them.

    .venv/bin/python benchmarks/live_map.py [--root data/phantom/test] [--model DIR] [--fps 20]
        [--no-viewer | --browser] [--set KEY=VALUE ...] [--out out/live-map] [--live-only] [--json FILE]

For every clip (``seed-*`` under each ``--root``, phantom sequences with ground truth):

1. **live**: a real ``colde-serve`` on loopback (one for the run; ``--set`` goes to it as
   ``--recon-config``); the clip streamed over the websocket at ``--fps`` while a second client
   polls what the viewer page polls, at its rate (``server/static/viewer.js``: the session list
   and state every 0.5 s, the frame and depth previews when a new frame was processed, the holes
   every second, the mesh and trajectory whenever the mesh version changed; ``--browser``: the page
   itself in headless Chromium, rendering on the same cores, which follows the newest session); at the end the
   session's mesh, holes and trajectory, scored by ``colde-eval recon``;
2. **offline**: ``colde-reconstruct`` on the same clip (with the same ``--set``), scored the same way.

Printed: one row per clip and map (ATE, accuracy, completeness, hole recall and precision at 1
cm^2 and 20 mm^2, coverage shown against the truth), the pooled rows, the live/offline ratios
against the issue's 15% bar, and the live stream's fps, latency p50 / p95 / p99, dropped and
lost, and the server's peak memory.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from report import ranges  # benchmarks/, beside this script
from stream_load import free_port, tree_rss_mib

from colde_core import overrides
from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence
from fusion.evaluate import evaluate_reconstruction
from server.client import ColdeClient, encode_frames

BIN = Path(sys.executable).parent
POLL_S, HOLES_S = 0.5, 1.0  # the viewer page's own rates


class ViewerPoller(threading.Thread):
    """What an open viewer page asks of the server while a session streams."""

    def __init__(self, url: str, sid: str) -> None:
        super().__init__(daemon=True, name="viewer-poller")
        self.url, self.sid = url, sid
        self.stop = threading.Event()
        self.requests = 0
        self.errors = 0

    def run(self) -> None:
        last_frame, mesh_version, last_holes = None, None, 0.0
        with httpx.Client(base_url=self.url, timeout=30) as http:
            while not self.stop.is_set():
                t0 = time.monotonic()
                try:
                    gets = ["/v1/sessions", f"/v1/sessions/{self.sid}"]
                    for path in gets:
                        r = http.get(path)
                        self.requests += 1
                    s = r.json()
                    if s["live"]["last_frame"] is not None and s["live"]["last_frame"] != last_frame:
                        last_frame = s["live"]["last_frame"]
                        for part in ("frame.jpg", "depth.png"):
                            http.get(f"/v1/sessions/{self.sid}/{part}")
                            self.requests += 1
                    if s["mesh"]["version"] != mesh_version:
                        mesh_version = s["mesh"]["version"]
                        http.get(f"/v1/sessions/{self.sid}/mesh", params={"format": "ply"})
                        http.get(f"/v1/sessions/{self.sid}/trajectory")
                        self.requests += 2
                    if time.monotonic() - last_holes > HOLES_S:
                        last_holes = time.monotonic()
                        http.get(f"/v1/sessions/{self.sid}/holes")
                        self.requests += 1
                except httpx.HTTPError:
                    self.errors += 1
                self.stop.wait(max(0.0, POLL_S - (time.monotonic() - t0)))


class BrowserViewer(threading.Thread):
    """The viewer page itself, rendered by headless Chromium (Debian's package, software GL) on
    the same cores: what a browser beside the service costs."""

    def __init__(self, url: str, sid: str) -> None:
        super().__init__(daemon=True, name="viewer-browser")
        self.url, self.sid = url, sid
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.requests = 0
        self.errors = 0

    def run(self) -> None:
        import shutil

        from playwright.sync_api import sync_playwright

        chromium = shutil.which("chromium") or "/usr/bin/chromium"
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=chromium, args=["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]
            )
            page = browser.new_page(viewport={"width": 1400, "height": 850})
            page.on("request", lambda r: setattr(self, "requests", self.requests + 1))
            page.on("requestfailed", lambda r: setattr(self, "errors", self.errors + 1))
            page.goto(f"{self.url}/")
            self.ready.set()
            while not self.stop.is_set():
                page.wait_for_timeout(250)
            browser.close()


def stream_live(client: ColdeClient, url: str, seq, fps: float, viewer: bool | str, out: Path) -> dict:
    sid = client.create_session(camera_to_json(seq.intrinsics))["session_id"]
    poller = (BrowserViewer(url, sid) if viewer == "browser" else ViewerPoller(url, sid)) if viewer else None
    if poller:
        poller.start()
        if isinstance(poller, BrowserViewer):
            poller.ready.wait(60)  # the page is up (it follows the newest session) before the first frame
    msgs: list[dict] = []
    seen: list[float] = []

    def on_message(m: dict) -> None:
        if m["type"] == "frame":
            msgs.append(m)
            seen.append(time.perf_counter())

    t0 = time.perf_counter()
    end = asyncio.run(client.stream(sid, list(encode_frames(seq)), fps=fps, on_message=on_message))
    wall = time.perf_counter() - t0
    if poller:
        poller.stop.set()
        poller.join()
    out.mkdir(parents=True, exist_ok=True)
    (out / "mesh.ply").write_bytes(client.mesh(sid))
    (out / "holes.json").write_text(json.dumps(client.holes(sid), indent=2))
    (out / "trajectory.txt").write_text(client.trajectory(sid))
    (out / "answers.json").write_text(json.dumps(msgs))  # every frame message, as the client saw it
    state = client.state(sid)
    client.delete(sid)
    lat = np.array([m["latency_ms"] for m in msgs if m["status"] in ("tracked", "lost")])
    n = len(msgs)
    return {
        "frames": n,
        "wall_s": wall,
        "fps": (sum(m["status"] in ("tracked", "lost") for m in msgs) - 1) / (seen[-1] - seen[0]) if n > 1 else 0.0,
        "dropped_at": ranges([m["index"] for m in msgs if m["status"] == "dropped"]),
        "latency_ms": {q: float(np.percentile(lat, int(q[1:]))) for q in ("p50", "p95", "p99")} if len(lat) else None,
        "dropped": sum(m["status"] == "dropped" for m in msgs),
        "lost": sum(m["status"] == "lost" for m in msgs),
        "viewer_requests": poller.requests if poller else 0,
        "viewer_errors": poller.errors if poller else 0,
        "end": end,
        "tracker": state.get("tracker"),
        "refiner": state.get("refiner"),
    }


def offline(seq_path: Path, out: Path, model: str | None, sets: list[str]) -> None:
    cmd = [str(BIN / "colde-reconstruct"), str(seq_path), "--out", str(out), "--quiet"]
    if model:
        cmd += ["--model", model]
    for kv in sets:
        cmd += ["--set", kv]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def scores(ev: dict) -> dict:
    def rp(h):
        if "recalled" not in h:  # the path was too short to judge
            return (None, None, 0, 0, 0, 0)
        return (h["recall"], h["precision"], h["recalled"], h["true_holes"], h["correct"], h["reported_in_range"])

    return {
        "ate_pct": 100 * ev["trajectory"]["ate_fraction_of_path"],
        "accuracy_mm": ev["surface"]["accuracy_median_mm"],
        "completeness": ev["surface"]["completeness"],
        "holes_1cm2": rp(ev["holes_1cm2"]),
        "holes_20mm2": rp(ev["holes"]),
        "coverage": (None if ev["coverage"].get("note") else ev["coverage"]["reported"], ev["coverage"]["true"]),
        "tracked": (ev["frames_tracked"], ev["frames_total"]),
    }


def pooled(rows: list[dict]) -> dict:
    def pool(key):
        tf = sum(r[key][2] or 0 for r in rows)
        t = sum(r[key][3] or 0 for r in rows)
        rm = sum(r[key][4] or 0 for r in rows)
        rep = sum(r[key][5] or 0 for r in rows)
        return (tf / t if t else None, rm / rep if rep else None, tf, t, rm, rep)

    return {
        "ate_pct": float(np.mean([r["ate_pct"] for r in rows])),
        "accuracy_mm": float(np.mean([r["accuracy_mm"] for r in rows])),
        "completeness": float(np.mean([r["completeness"] for r in rows])),
        "holes_1cm2": pool("holes_1cm2"),
        "holes_20mm2": pool("holes_20mm2"),
        "coverage_error": float(
            np.mean(
                [abs(r["coverage"][0] - r["coverage"][1]) * 100 for r in rows if None not in r["coverage"]]
                or [float("nan")]
            )
        ),
        "tracked": (sum(r["tracked"][0] for r in rows), sum(r["tracked"][1] for r in rows)),
    }


def fmt_rp(h) -> str:
    r, p, tf, t, rm, rep = h
    fr = f"{r:.2f} ({tf}/{t})" if r is not None else "-"
    fp = f"{p:.2f} ({rm}/{rep})" if p is not None else "-"
    return f"{fr} / {fp}"


def print_tables(seqs: list[Path], rows: dict, streams: list[dict], peak_mib: float) -> None:
    """The live and offline maps of every clip, pooled, live against offline, and the live speed."""
    print(
        "\n| clip | map | tracked | ATE % | accuracy mm | completeness "
        "| 1 cm^2 recall / precision | 20 mm^2 recall / precision | coverage "
        "shown / true |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for i, seq_path in enumerate(seqs):
        for kind in ("live", "offline"):
            r = rows[kind][i]
            cov = r["coverage"]
            covs = (
                f"{100 * cov[0]:.1f}% / {100 * cov[1]:.1f}%"
                if None not in cov
                else "not judged"
                if cov[1] is not None
                else "-"
            )
            print(
                f"| {seq_path.name} | {kind} | {r['tracked'][0]}/{r['tracked'][1]} "
                f"| {r['ate_pct']:.2f} | {r['accuracy_mm']:.3f} | {100 * r['completeness']:.1f}% "
                "| "
                f"{fmt_rp(r['holes_1cm2'])} | {fmt_rp(r['holes_20mm2'])} | {covs} |"
            )
    pools = {k: pooled(v) for k, v in rows.items()}
    for kind in ("live", "offline"):
        r = pools[kind]
        print(
            f"| **all {len(seqs)}** | {kind} | {r['tracked'][0]}/{r['tracked'][1]} "
            f"| {r['ate_pct']:.2f} | {r['accuracy_mm']:.3f} | {100 * r['completeness']:.1f}% "
            "| "
            f"{fmt_rp(r['holes_1cm2'])} | {fmt_rp(r['holes_20mm2'])} | mean "
            f"abs error {r['coverage_error']:.1f} points |"
        )
    lv, of = pools["live"], pools["offline"]
    acc = lv["accuracy_mm"] / of["accuracy_mm"] - 1
    comp = lv["completeness"] / of["completeness"] - 1
    rec = (lv["holes_1cm2"][0] or 0) / (of["holes_1cm2"][0] or 1) - 1
    print(
        f"\nlive against offline: accuracy {100 * acc:+.1f}% (worse if "
        f"+), completeness {100 * comp:+.1f}%, 1 cm^2 hole recall {100 * rec:+.1f}% "
        f"(bar: within 15%); live 1 cm^2 precision {lv['holes_1cm2'][1] or 0:.2f} (bar 0.6)"
    )
    lat = np.array([s["latency_ms"]["p95"] for s in streams])
    frames = sum(s["frames"] for s in streams)
    print(
        f"live stream: {np.mean([s['fps'] for s in streams]):.1f} fps, latency p50 / p95 / p99 "
        + " / ".join(f"{np.median([s['latency_ms'][q] for s in streams]):.1f}" for q in ("p50", "p95", "p99"))
        + f" ms (median over clips; worst clip p95 {lat.max():.1f}), dropped "
        f"{sum(s['dropped'] for s in streams)}/{frames}, "
        f"lost {sum(s['lost'] for s in streams)}/{frames}; server peak {peak_mib:.0f} MiB"
    )


def print_stream(name: str, s: dict) -> None:
    """One clip's live stream: fps, latency, drops, the viewer's requests, the refiner."""
    refined = f", refined {s['refiner']['refined']}, passed over {s['refiner']['passed_over']}" if s["refiner"] else ""
    print(
        f"{name} live: {s['fps']:.1f} fps, p95 {s['latency_ms']['p95']:.1f} ms, dropped {s['dropped']} "
        f"({s['dropped_at'] or 'none'}), lost {s['lost']}, viewer requests {s['viewer_requests']} "
        f"({s['viewer_errors']} failed); tracker {s['tracker']}" + refined,
        flush=True,
    )


def busy_processes(n: int, seconds: float) -> list[subprocess.Popen]:
    """``n`` processes that each keep a core busy and exit by themselves after ``seconds``."""
    spin = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"
    return [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(n)]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--root", action="append", help="folder of seed-* phantom sequences; repeatable (default data/phantom/test)"
    )
    p.add_argument("--model", help="model folder (default: the shipped one)")
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--no-viewer", action="store_true", help="no client polling the viewer's routes")
    p.add_argument(
        "--browser",
        action="store_true",
        help="the viewer page in headless Chromium instead of the poller (Debian's chromium; scripts/install.sh dev)",
    )
    p.add_argument("--threads", type=int, help="colde-serve --threads (the network runtime's)")
    p.add_argument("--fusion-threads", type=int, help="colde-serve --fusion-threads (process-wide, OpenVINO's too)")
    p.add_argument(
        "--live-only", action="store_true", help="score the live maps against the offline maps already in --out"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="fusion/config.py setting for both maps (JSON values)",
    )
    p.add_argument(
        "--load",
        type=int,
        default=0,
        help="busy processes beside the server while it streams (each spins a core and ends by itself)",
    )
    p.add_argument("--out", default="out/live-map")
    p.add_argument("--json")
    return p


def serve_command(args, port: int, out: Path, config: Path | None) -> list[str]:
    cmd = [str(BIN / "colde-serve"), "--port", str(port), "--log-level", "warning", "--data-dir", str(out / "sessions")]
    cmd += (["--model", args.model] if args.model else []) + (["--recon-config", str(config)] if config else [])
    for flag, value in (("--threads", args.threads), ("--fusion-threads", args.fusion_threads)):
        cmd += [flag, str(value)] if value is not None else []
    return cmd


def main() -> None:
    args = build_parser().parse_args()
    seqs = [s for root in args.root or ["data/phantom/test"] for s in sorted(Path(root).glob("seed-*"))]
    if not seqs:
        sys.exit("live_map: no seed-* sequences under " + ", ".join(args.root or ["data/phantom/test"]))
    out = Path(args.out)
    config = None
    if args.set:
        config = Path(tempfile.mkdtemp()) / "recon.json"
        config.write_text(json.dumps(overrides.nested(overrides.parse(args.set))))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen(
        serve_command(args, port, out, config), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    peak = [0.0]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], tree_rss_mib(proc.pid))
            time.sleep(0.5)

    rows = {"live": [], "offline": []}
    streams, load = [], []
    try:
        client = ColdeClient(url)
        health = client.wait_until_up()
        print(
            f"server: model {health['model']}, runtime {health['providers'][0]} {health.get('inference_precision')}; "
            f"viewer {'off' if args.no_viewer else ('Chromium' if args.browser else 'poller')}; {args.fps:g} fps"
            + (f"; set {' '.join(args.set)}" if args.set else ""),
            flush=True,
        )
        threading.Thread(target=sample, daemon=True).start()
        load += busy_processes(args.load, seconds=60 + 30 * len(seqs))
        if args.load:
            print(f"load: {args.load} busy processes beside the server", flush=True)
        for seq_path in seqs:
            seq = open_sequence(seq_path)
            live_out = out / "live" / seq_path.name
            s = stream_live(
                client, url, seq, args.fps, False if args.no_viewer else ("browser" if args.browser else True), live_out
            )
            streams.append(s)
            rows["live"].append({"seq": seq_path.name, **scores(evaluate_reconstruction(live_out, seq_path))})
            print_stream(seq_path.name, s)
    finally:
        stop.set()
        for busy in load:
            busy.kill()
        proc.terminate()
        proc.wait(timeout=60)
    for seq_path in seqs:  # offline after the server is gone: nothing else on the cores
        off_out = out / "offline" / seq_path.name
        if not (args.live_only and (off_out / "mesh.ply").is_file()):
            offline(
                seq_path,
                off_out,
                args.model,
                [kv for kv in args.set if not kv.startswith("deferred") and not kv.startswith("refiner")],
            )
        rows["offline"].append({"seq": seq_path.name, **scores(evaluate_reconstruction(off_out, seq_path))})

    print_tables(seqs, rows, streams, peak[0])
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "rows": rows,
                    "pooled": {k: pooled(v) for k, v in rows.items()},
                    "streams": streams,
                    "peak_mib": peak[0],
                    "set": args.set,
                },
                indent=2,
                default=str,
            )
        )


if __name__ == "__main__":
    main()
