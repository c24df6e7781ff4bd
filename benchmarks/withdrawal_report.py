"""The withdrawal report of real sessions, checked against the phantom's truth.

    .venv/bin/python benchmarks/withdrawal_report.py [--root data/phantom/test] [--model DIR]
        [--fps 20] [--minutes M] [--out out/withdrawal-report] [--json FILE]

For every clip (``seed-*`` under ``--root``, phantom sequences with ground truth), a real
``colde-serve`` on loopback (``--queue-frames 64``: every frame mapped, so that the map is the
clip's and not the CPU's), the clip streamed over the websocket at ``--fps``, then:

- the holes of ``/holes`` against the report's (the same ids, in order);
- each hole's thumbnail outline against the true unsurveyed wall (``fusion.evaluate.outline_overlaps``),
  for every hole and for those the evaluation finds on true unsurveyed wall (``colde-eval recon``);
- the coverage series' last point against the session's coverage;
- the speed series' mean against the trajectory's own (frame index / fps, one-second windows) and
  against the truth's (``poses.txt``, mm);
- the time to answer ``/report`` and ``/report.json``.

``--minutes M``: afterwards one more session, the clips streamed one after another, again and
again, for M minutes at ``--fps`` (the default queue: frames are dropped as in a procedure), and
the report's time measured on it (the median of 3), with its size.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from stream_load import free_port

from colde_core import tum
from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence
from fusion.evaluate import evaluate_reconstruction, outline_overlaps
from server.client import ColdeClient, encode_frames, save_results

BIN = Path(sys.executable).parent


def start_server(model: str | None, data_dir: Path, queue_frames: int | None) -> tuple[subprocess.Popen, str]:
    port = free_port()
    args = [str(BIN / "colde-serve"), "--port", str(port), "--data-dir", str(data_dir)]
    args += ["--model", model] if model else []
    args += ["--queue-frames", str(queue_frames)] if queue_frames else []
    log = open(data_dir / "server.log", "w")
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    ColdeClient(url).wait_until_up(90)
    return proc, url


def window_speed(frames: np.ndarray, positions: np.ndarray, fps: float) -> float:
    """Mean over one-second windows of frame index / fps of the displacement over the time apart."""
    t = np.asarray(frames, float) / fps
    out = []
    for b in range(int(t[-1]) + 1):
        k = np.flatnonzero((t >= b) & (t < b + 1))
        if len(k) >= 2 and t[k[-1]] > t[k[0]]:
            out.append(np.linalg.norm(positions[k[-1]] - positions[k[0]]) / (t[k[-1]] - t[k[0]]))
    return float(np.mean(out)) if out else float("nan")


def timed_get(url: str, path: str) -> tuple[float, httpx.Response]:
    t0 = time.perf_counter()
    r = httpx.get(url + path, timeout=120)
    return time.perf_counter() - t0, r


def check_clip(url: str, seq_path: Path, fps: float, out: Path) -> dict:
    seq = open_sequence(seq_path)
    client = ColdeClient(url)
    sid = client.create_session(camera_to_json(seq.intrinsics))["session_id"]
    asyncio.run(client.stream(sid, encode_frames(seq), fps=fps))
    holes = client.holes(sid)
    json_s, r = timed_get(url, f"/v1/sessions/{sid}/report.json")
    report = r.json()
    page_s, page = timed_get(url, f"/v1/sessions/{sid}/report")
    folder = out / seq_path.name
    save_results(client, sid, folder)
    (folder / "report.json").write_text(json.dumps(report))
    detail = evaluate_reconstruction(folder, seq_path)["holes"]
    overlap = outline_overlaps(report, seq_path)
    correct = {d["id"] for d in detail.get("reported_detail", []) if d["correct"]}
    frames, poses = tum.read(folder / "trajectory.txt")
    mm = report["units"].get("mm_per_unit") or float("nan")
    speeds = [v for _, v in report["speed_series"] if v is not None]
    gt_idx, gt_poses = tum.read(seq_path / "poses.txt")
    keep = np.isin(gt_idx, frames)
    return {
        "clip": seq_path.name,
        "holes": len(holes["holes"]),
        "same_holes": [h["id"] for h in holes["holes"]] == [h["id"] for h in report["holes"]],
        "outlines_on_true_wall": overlap["overlapping"],
        "correct_holes": len(correct),
        "correct_outlined": sum(1 for h in overlap["per_hole"] if h["id"] in correct and h["overlaps"]),
        "series_end": report["coverage_series"][-1][1] if report["coverage_series"] else None,
        "coverage": holes["coverage"].get("fraction"),
        "speed_mean": float(np.mean(speeds)) if speeds else float("nan"),
        "speed_trajectory": window_speed(frames, poses[:, :3, 3] * mm, fps),
        "speed_truth": window_speed(gt_idx[keep], gt_poses[keep][:, :3, 3], fps),
        "json_s": json_s,
        "page_s": page_s,
        "page_kib": len(page.content) / 1024,
        "frames": report["frames"],
    }


def long_session(url: str, seqs: list[Path], fps: float, minutes: float) -> dict:
    """One session fed the clips in a loop for ``minutes``; the report's time and size on it."""
    clips = [open_sequence(p) for p in seqs]
    encoded = [list(encode_frames(s)) for s in clips]
    total = int(minutes * 60 * fps)
    client = ColdeClient(url)
    sid = client.create_session(camera_to_json(clips[0].intrinsics))["session_id"]
    stream = itertools.islice(itertools.cycle(itertools.chain.from_iterable(encoded)), total)
    asyncio.run(client.stream(sid, stream, fps=fps))
    times, size = [], 0
    for _ in range(3):
        seconds, page = timed_get(url, f"/v1/sessions/{sid}/report")
        times.append(seconds)
        size = len(page.content)
    json_s, r = timed_get(url, f"/v1/sessions/{sid}/report.json")
    report = r.json()
    return {
        "frames": total,
        "duration_s": report["duration_s"],
        "holes": len(report["holes"]),
        "page_s_median": statistics.median(times),
        "page_s": times,
        "json_s": json_s,
        "page_kib": size / 1024,
        "counts": report["frames"],
    }


def fraction(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def print_rows(rows: list[dict]) -> None:
    print(
        f"{'clip':<11} {'holes':>5} {'same':>5} {'outlined':>9} {'correct':>8} {'series end':>11} "
        f"{'speed mm/s: report':>19} {'trajectory':>10} {'truth':>6} {'json s':>7} {'page s':>7} {'KiB':>6}"
    )
    for r in rows:
        print(
            f"{r['clip']:<11} {r['holes']:>5} {str(r['same_holes']):>5} "
            f"{r['outlines_on_true_wall']:>4}/{r['holes']:<4} "
            f"{r['correct_outlined']:>3}/{r['correct_holes']:<4} "
            f"{fraction(r['series_end']):>5}={fraction(r['coverage']):<5} "
            f"{r['speed_mean']:>19.2f} {r['speed_trajectory']:>10.2f} {r['speed_truth']:>6.2f} {r['json_s']:>7.2f} "
            f"{r['page_s']:>7.2f} {r['page_kib']:>6.0f}"
        )
    holes = sum(r["holes"] for r in rows)
    on = sum(r["outlines_on_true_wall"] for r in rows)
    correct, outlined = sum(r["correct_holes"] for r in rows), sum(r["correct_outlined"] for r in rows)
    print(
        f"pooled: {on} of {holes} outlines on the true unsurveyed wall ({100 * on / max(1, holes):.0f}%); "
        f"{outlined} of the {correct} holes found on true unsurveyed wall ({100 * outlined / max(1, correct):.0f}%)"
    )
    err = [abs(r["speed_mean"] / r["speed_trajectory"] - 1) for r in rows]
    print(f"speed series against the trajectory's: at most {100 * np.nanmax(err):.1f}% apart")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", default="data/phantom/test")
    p.add_argument("--model", default=None, help="model folder (default: the shipped model)")
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--minutes", type=float, default=0.0, help="then a session this long, for the report's time")
    p.add_argument("--out", default="out/withdrawal-report")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    seqs = sorted(Path(args.root).glob("seed-*"))
    if not seqs:
        sys.exit(f"withdrawal_report: no seed-* clips under {args.root} (scripts/phantom_dataset.py renders them)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {}
    proc, url = start_server(args.model, out, 64)
    try:
        rows = [check_clip(url, s, args.fps, out) for s in seqs]
    finally:
        proc.terminate()
        proc.wait(30)
    print_rows(rows)
    result["clips"] = rows
    if args.minutes > 0:
        (out / "long").mkdir(exist_ok=True)
        proc, url = start_server(args.model, out / "long", None)
        try:
            result["long"] = long = long_session(url, seqs, args.fps, args.minutes)
        finally:
            proc.terminate()
            proc.wait(30)
        print(
            f"after {long['duration_s'] / 60:.1f} min ({long['frames']} frames sent, {long['counts']['dropped']} "
            f"dropped, {long['holes']} holes): /report in {long['page_s_median']:.2f} s (median of 3; "
            f"{long['page_kib']:.0f} KiB), /report.json in {long['json_s']:.2f} s"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
