"""The user benchmarks, each run from the repository root as the README says, on a tiny clip: they
finish, and the figures they print are the ones they promise (and, where the truth is known, sane)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MODEL = str(ROOT / "models" / "colde-phantom")


def run(script: str, *args: str, timeout: float = 300) -> str:
    """``python benchmarks/SCRIPT args`` from the repository root; its stdout (a failure shows stderr)."""
    done = subprocess.run(
        [sys.executable, f"benchmarks/{script}", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.fixture(scope="module")
def colons(phantom_seq, tmp_path_factory):
    """A folder of seed-* sequences, as the benchmarks expect: the session's 30-frame phantom clip."""
    root = tmp_path_factory.mktemp("colons")
    (root / "seed-3").symlink_to(phantom_seq[0])
    return root


def number(pattern: str, text: str) -> float:
    found = re.search(pattern, text)
    assert found, f"{pattern!r} not in:\n{text}"
    return float(found.group(1))


def test_phantom_benchmark_renders_and_its_truth_lies_on_the_mesh():
    out = run("phantom.py", "--frames", "3", "--width", "64", "--height", "48")
    assert number(r"render only \(ray cast \+ shade \+ expose\): ([\d.]+) fps", out) > 0
    assert number(r"depth back-projected onto mesh.ply: median ([\d.]+) mm", out) < 0.05


def test_recon_phantom_scores_the_true_depth_and_poses_map_well(colons, tmp_path):
    out = run(
        "recon_phantom.py", "--root", str(colons), "--depth-source", "gt", "--pose-source", "gt", "--out", str(tmp_path)
    )
    row = next(line for line in out.splitlines() if line.startswith("| **all 1**"))
    cells = [c.strip() for c in row.split("|")]
    assert cells[2] == "30/30"  # every frame tracked
    assert float(cells[4]) < 0.5  # accuracy median, mm: the truth fused
    assert float(cells[5].rstrip("%")) > 80  # completeness of the surveyed wall


def test_depth_ceiling_fuses_the_network_depth_with_true_poses(colons, tmp_path):
    out = run("depth_ceiling.py", "--root", str(colons), "--model", MODEL, "--out", str(tmp_path))
    accuracy = number(r"all 1 \(means\): accuracy ([\d.]+) mm", out)
    completeness = number(r"all 1 \(means\): accuracy [\d.]+ mm, completeness ([\d.]+)%", out)
    assert 0 < accuracy < 10 and 0 < completeness <= 100


def test_bench_streams_the_clip_fast_and_paced_and_times_the_network(colons):
    out = run("bench.py", "--clip", str(colons / "seed-3"), "--frames", "10", "--model", MODEL)
    fast = number(r"== as fast as possible: ([\d.]+) fps end to end", out)
    paced = number(r"== paced at 20 fps: ([\d.]+) fps end to end", out)
    assert fast > 0 and paced > 0
    assert "machine: " in out and "depth+normal network alone" in out
    assert number(r"dropped (\d+)/10", out) <= 10


def test_stream_load_answers_a_short_stream_through_a_real_server(colons):
    out = run("stream_load.py", "--k", "1", "--seconds", "2", "--clip", str(colons / "seed-3"), "--model", MODEL)
    row = next(line.split() for line in out.splitlines() if re.match(r"\s+1\s+\d+\s+\d+", line))
    sent, answered = int(row[1]), int(row[2])
    assert sent > 0 and answered == sent  # every frame sent was answered


@pytest.fixture(scope="module")
def long_colon(tmp_path_factory):
    """A folder with one 80-frame phantom clip at 160 x 128 (4 s at 20 fps): long enough that the
    live map is judged on its steady state, not on its first second."""
    from colde_core.phantom import PhantomConfig, simulate

    root = tmp_path_factory.mktemp("long")
    simulate(PhantomConfig(seed=3, frames=80, width=160, height=128), root / "seed-3", progress=False)
    return root


def test_live_map_under_load_answers_every_frame_and_keeps_most_of_the_offline_map(long_colon, tmp_path):
    """One core taken by a busy process beside the server (``--load 1``): every frame of the clip is
    still answered, and the live map keeps at least 0.5x the offline map's completeness at no more
    than 2x its accuracy in mm. The factors are loose on purpose, for a CPU this test has not seen;
    a full clip is held to 0.7x and 1.3x (``benchmarks/live_map.py``). On a 2-core Zen 5 the live map
    made 0.8x and 1.5-1.6x with its server, the client and two busy processes all on one core."""
    args = ["--root", str(long_colon), "--out", str(tmp_path), "--no-viewer", "--model", MODEL, "--load", "1"]
    out = run("live_map.py", *args, timeout=600)
    assert "load: 1 busy processes" in out and "live against offline: accuracy" in out
    assert re.search(r"dropped \d+/80, lost \d+/80;", out), out  # an answer for each of the clip's 80 frames
    cells = {
        kind: next(x for x in out.splitlines() if x.startswith(f"| **all 1** | {kind} |")).split("|")
        for kind in ("live", "offline")
    }
    assert re.fullmatch(r" 80/80 ", cells["offline"][3])  # offline: every frame
    accuracy = {kind: float(c[5]) for kind, c in cells.items()}
    completeness = {kind: float(c[6].strip().rstrip("%")) for kind, c in cells.items()}
    assert completeness["offline"] > 30, out
    assert completeness["live"] >= 0.5 * completeness["offline"], out
    assert accuracy["live"] <= 2.0 * accuracy["offline"], out
    assert number(r"live stream: ([\d.]+) fps", out) > 15


def test_withdrawal_report_checks_each_clips_report_and_times_a_longer_session(colons, tmp_path):
    args = ["--root", str(colons), "--out", str(tmp_path), "--model", MODEL, "--minutes", "0.05"]
    out = run("withdrawal_report.py", *args, timeout=600)
    row = next(x for x in out.splitlines() if x.startswith("seed-3 "))
    assert row.split()[2] == "True"  # the report's holes are /holes'
    assert "speed series against the trajectory's" in out  # (no mm on this clip yet: too short for the lumen prior)
    assert number(r"/report in ([\d.]+) s", out) > 0 and "(60 frames sent" in out  # 3 s at 20 fps
