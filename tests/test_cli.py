"""The installed console scripts, run as a user runs them."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def run(*args):
    beside = Path(sys.executable).parent / args[0]  # the venv's scripts, even when it is not on PATH
    exe = str(beside) if beside.exists() else shutil.which(args[0])
    assert exe, f"{args[0]} is not installed on PATH"
    return subprocess.run([exe, *args[1:]], capture_output=True, text=True, timeout=300)


def test_colde_sim_writes_a_sequence_and_a_preview(tmp_path):
    out = tmp_path / "clip"
    r = run(
        "colde-sim", str(out), "--seed", "5", "--frames", "6", "--width", "96", "--height", "80", "--preview", "--quiet"
    )
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout and "fps" in r.stdout
    assert len(list((out / "rgb").glob("*.png"))) == 6
    assert (out / "preview.png").stat().st_size > 1000
    meta = json.loads((out / "camera.json").read_text())
    assert (meta["width"], meta["height"]) == (96, 80)
    summary = json.loads((out / "phantom.json").read_text())
    assert summary["seed"] == 5 and summary["frames"] == 6


@pytest.mark.parametrize(
    "args, message",
    [
        (["--frames", "0"], "frames must be at least 1"),
        (["--width", "8"], "image size must be at least 16 x 16"),
        (["--fov", "200"], "hfov_deg must be within 30 and 160"),
    ],
)
def test_colde_sim_bad_arguments_fail_clearly(tmp_path, args, message):
    r = run("colde-sim", str(tmp_path / "x"), *args, "--quiet")
    assert r.returncode == 2
    assert message in r.stderr
    assert not (tmp_path / "x" / "rgb").exists()


def test_colde_sim_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("precious")
    r = run("colde-sim", str(tmp_path), "--frames", "2", "--quiet")
    assert r.returncode == 2 and "is not empty" in r.stderr
    assert (tmp_path / "keep.txt").read_text() == "precious"


def test_set_overrides_are_parsed_in_one_place():
    from colde_core import overrides

    flat = overrides.parse(
        ["loss.alpha=0.5", "tracker.method=frame", "volume.max_view_angle_deg=null", "stages=[1, 2]"]
    )
    assert flat == {"loss.alpha": 0.5, "tracker.method": "frame", "volume.max_view_angle_deg": None, "stages": [1, 2]}
    assert overrides.nested(flat)["loss"] == {"alpha": 0.5}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        overrides.parse(["novalue"])
