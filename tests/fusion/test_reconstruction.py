"""The per-frame Reconstruction on a phantom clip: ground-truth runs, bad frames, the mesher
process, colde-reconstruct and colde-eval recon."""

import json
import re
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from colde_core.readers import open_sequence
from fusion.config import ReconConfig
from fusion.reconstruction import Reconstruction

BIN = Path(sys.executable).parent


def gt_config(**kw):
    return ReconConfig(depth_source="gt", pose_source="gt", **kw)


def test_ground_truth_run_builds_a_mesh_on_the_wall(phantom_seq):
    import open3d as o3d
    import open3d.core as o3c

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    with Reconstruction(seq.intrinsics, gt_config(), background=False) as recon:
        results = [recon.step(seq[i]) for i in range(len(seq))]
        update = recon.finish()
    assert [r.status for r in results] == ["tracked"] * len(seq)
    assert all(set(r.timings_ms) >= {"depth", "pose", "track", "integrate"} for r in results)
    assert len(update.triangles) > 1000
    gt = o3d.io.read_triangle_mesh(str(path / "mesh.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    dist = scene.compute_distance(o3c.Tensor(update.vertices)).numpy()
    assert np.median(dist) < 0.5
    assert update.report.frame == len(seq) - 1


def test_bad_frames_are_rejected_and_the_session_goes_on(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    with Reconstruction(seq.intrinsics, gt_config(), background=False) as recon:
        good = recon.step(seq[0])
        wrong_size = recon.step(replace(seq[1], rgb=seq[1].rgb[:-2]))
        black = recon.step(replace(seq[2], rgb=np.zeros_like(seq[2].rgb)))
        nan_depth = seq[3]
        nan_depth.depth_mm = nan_depth.depth_mm.copy()
        nan_depth.depth_mm[5, 5] = np.nan
        nan = recon.step(nan_depth)
        after = recon.step(seq[4])
    assert good.status == "tracked" and after.status == "tracked"
    assert wrong_size.status == black.status == nan.status == "rejected"
    assert "the session's camera is 160x128" in wrong_size.error
    assert "blank" in black.error and "NaN" in nan.error
    assert recon.counts == {"tracked": 2, "lost": 0, "rejected": 3, "skipped": 0}


def test_frames_without_geometry_are_skipped_with_a_reason_and_nothing_is_fused(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    red = np.zeros_like(seq[2].rgb)
    red[..., 0] = 200  # the tip against the wall: saturated red, no texture
    flood = np.full_like(seq[3].rgb, 255)
    flood[:4] = 0  # not blank: a flood of glare
    with Reconstruction(seq.intrinsics, gt_config(), background=False) as recon:
        first = recon.step(seq[0])
        dark = recon.step(replace(seq[1], rgb=(seq[1].rgb // 16)))
        redout = recon.step(replace(seq[2], rgb=red))
        glare = recon.step(replace(seq[3], rgb=flood))
        fused = len(recon.poses)
        after = recon.step(seq[4])
    assert first.status == "tracked" and after.status == "tracked"
    assert (dark.status, redout.status, glare.status) == ("skipped", "skipped", "skipped")
    assert "too dark" in dark.error and "red-out" in redout.error and "blown out" in glare.error
    assert fused == 1 and len(recon.poses) == 2  # the skipped frames added nothing to the map
    assert recon.counts == {"tracked": 2, "lost": 0, "rejected": 0, "skipped": 3}


def test_model_depth_needs_a_model(phantom_seq):
    seq = open_sequence(phantom_seq[0])
    with pytest.raises(ValueError, match="needs a model"):
        Reconstruction(seq.intrinsics, ReconConfig())


def test_mesher_process_delivers_updates_off_the_frame_path(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = gt_config()
    cfg.holes.interval_s = 0.0
    seen = []
    with Reconstruction(seq.intrinsics, cfg, background=True, on_update=lambda u: seen.append(u.version)) as recon:
        for i in range(len(seq)):
            recon.step(seq[i])
        update = recon.finish()
    assert recon.mesher._proc is not None  # a real child process did the work
    assert len(seen) >= 2 and seen == sorted(seen)
    assert update.version == seen[-1] and len(update.triangles) > 1000


def test_a_paused_stream_gets_its_last_frames_into_the_mesh_by_refresh(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = gt_config()
    cfg.holes.interval_s = 1e9  # no update is due while streaming, but perhaps the first frame's
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        for i in range(len(seq)):
            recon.step(seq[i])
        streamed = recon.latest
        held_back = recon.refresh()  # not yet due
        recon.cfg.holes.interval_s = 0.0
        sent = recon.refresh()
        refreshed = recon.latest
        again = recon.refresh()  # nothing new since
    assert streamed.report.frame <= 0 and not held_back
    assert sent and refreshed.report.frame == len(seq) - 1 and refreshed.version == streamed.version + 1
    assert len(refreshed.triangles) > 2 * len(streamed.triangles)
    assert not again


def test_cli_reconstructs_and_scores_a_phantom(phantom_seq, tmp_path):
    path, _, _ = phantom_seq
    out = tmp_path / "recon"
    run = subprocess.run(
        [
            BIN / "colde-reconstruct",
            str(path),
            "--out",
            str(out),
            "--depth-source",
            "gt",
            "--pose-source",
            "gt",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    for name in ("mesh.ply", "holes.json", "trajectory.txt", "picture.png", "summary.json", "report.html"):
        assert (out / name).stat().st_size > 0
    report = json.loads((out / "report.json").read_text())
    assert report["frames"]["received"] == 30 and report["frames"]["tracked"] == 30
    assert report["duration_s"] == pytest.approx(29 / 20.0)  # the clip's own frame times (20 fps)
    import trimesh

    mesh = trimesh.load(out / "mesh.ply")
    assert len(mesh.faces) > 1000
    lines = (out / "trajectory.txt").read_text().splitlines()
    assert len(lines) == 30 and len(lines[0].split()) == 8
    holes = json.loads((out / "holes.json").read_text())
    assert {"holes", "coverage", "frame"} <= set(holes)
    ev = subprocess.run(
        [BIN / "colde-eval", "recon", str(out), str(path), "--json", str(tmp_path / "e.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ev.returncode == 0, ev.stderr
    result = json.loads((tmp_path / "e.json").read_text())
    assert result["trajectory"]["ate_rmse_mm"] < 1e-3
    assert result["surface"]["completeness"] > 0.95
    assert result["surface"]["accuracy_median_mm"] < 0.5


def test_the_evaluation_gives_the_areas_behind_the_coverage_figure(tmp_path):
    """colde-eval recon's coverage: the seen and unseen wall, reported (after the Sim(3) scale)
    and true, whose shares are the two coverage figures; on true depth and poses the map's seen
    wall is the phantom's."""
    from colde_core.phantom import PhantomConfig, simulate
    from fusion.evaluate import evaluate_reconstruction
    from fusion.run import reconstruct_sequence

    seq = tmp_path / "seq"
    simulate(PhantomConfig(seed=3, frames=90, width=160, height=128), seq, progress=False)
    cfg = gt_config()
    cfg.volume.max_blocks = 8000
    reconstruct_sequence(open_sequence(seq), tmp_path / "out", cfg, progress=False)
    cov = evaluate_reconstruction(tmp_path / "out", seq)["coverage"]
    assert cov["true"] is not None
    seen, unseen = cov["seen_mm2"], cov["unseen_mm2"]
    assert seen["true"] / (seen["true"] + unseen["true"]) == pytest.approx(cov["true"], rel=1e-6)
    assert seen["reported"] / (seen["reported"] + unseen["reported"]) == pytest.approx(cov["reported"], rel=1e-3)
    assert seen["reported"] == pytest.approx(seen["true"], rel=0.15)
    # a 90-frame clip's segment is a sliver: the report gives no coverage figure, so no error
    report = json.loads((tmp_path / "out" / "holes.json").read_text())
    scale = json.loads((tmp_path / "out" / "summary.json").read_text())["depth_scale"]
    assert (
        report["coverage"]["judged"] is False and report["coverage"]["judged_length"] < cfg.holes.judged_min_rel * scale
    )
    assert cov["error_points"] is None and "no coverage" in cov["note"]


def test_the_evaluation_reads_a_run_of_another_version(tmp_path):
    """A summary.json naming a hole setting this version does not know is read with a warning:
    the settings it knows are the run's, the unknown one is left out."""
    from fusion.evaluate import _hole_config

    (tmp_path / "summary.json").write_text(
        json.dumps({"config": {"holes": {"end_margin_rel": 0.5, "from_the_future": 3}}})
    )
    with pytest.warns(UserWarning, match="from_the_future"):
        cfg = _hole_config(tmp_path)
    assert cfg.end_margin_rel == 0.5


def test_the_true_holes_end_where_the_finder_ends_on_a_fisheye(tmp_path):
    """The true segment's end margin is a multiple of the depth scale the finder read from the
    first frame as the run saw it (undistorted), not from the raw fisheye frame, whose rim sees
    the near wall and reads a depth a third smaller."""
    from colde_core import tum
    from colde_core.phantom import PhantomConfig, simulate
    from fusion.evaluate import _hole_config, first_view_depth, read_mesh, true_holes
    from fusion.run import reconstruct_sequence

    seq = tmp_path / "seq"
    simulate(
        PhantomConfig(
            seed=3,
            frames=90,
            width=160,
            height=128,
            hfov_deg=108.81,
            overrides={"appearance.distortion": ["fisheye", [0.0, 0.0, 0.0, 0.0]]},
        ),
        seq,
        progress=False,
    )
    cfg = gt_config()
    cfg.volume.max_blocks = 8000
    out = tmp_path / "out"
    summary = reconstruct_sequence(open_sequence(seq), out, cfg, progress=False)
    s = open_sequence(seq)
    raw, view = s[0].depth_mm, first_view_depth(s, out)
    assert np.median(view[view > 0]) == pytest.approx(summary["depth_scale"], rel=0.01)
    assert np.median(raw[raw > 0]) < 0.9 * summary["depth_scale"]
    gv, gtri = read_mesh(seq / "mesh.ply")
    _, poses = tum.read(seq / "poses.txt")
    ends = {}
    for name, d0 in (("raw", None), ("view", view)):
        truth = true_holes(gv, gtri, np.load(seq / "surveyed.npy"), np.array(poses), _hole_config(out), s, d0)
        assert truth is not None
        ends[name] = truth["end_margin_mm"]
    assert ends["view"] == pytest.approx(_hole_config(out).end_margin_rel * summary["depth_scale"], rel=0.01)
    assert ends["raw"] < 0.9 * ends["view"]


def test_cli_errors_are_clear(tmp_path):
    run = subprocess.run(
        [
            BIN / "colde-reconstruct",
            str(tmp_path / "nope"),
            "--out",
            str(tmp_path / "o"),
            "--depth-source",
            "gt",
            "--pose-source",
            "gt",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and "colde-reconstruct: error:" in run.stderr
    bad = subprocess.run(
        [BIN / "colde-reconstruct", str(tmp_path), "--out", str(tmp_path / "o"), "--set", "volume.nope=1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "unknown key" in bad.stderr


def test_keyframe_tracker_follows_ground_truth_depth(phantom_seq):
    from colde_core.geometry import invert_pose

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = ReconConfig(depth_source="gt", pose_source="track")
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        results = [recon.step(seq[i]) for i in range(15)]
    G0 = seq[0].T_world_cam
    moved = np.linalg.norm((invert_pose(G0) @ seq[14].T_world_cam)[:3, 3])
    errors = [
        np.linalg.norm(r.T_world_cam[:3, 3] - (invert_pose(G0) @ seq[r.index].T_world_cam)[:3, 3])
        for r in results
        if r.status == "tracked"
    ]
    assert len(errors) == 15
    assert moved > 3.0  # the camera really moved ...
    assert max(errors) < 0.15 * moved  # ... and the tracker followed it
    rigid = [np.abs(r.T_world_cam[:3, :3].T @ r.T_world_cam[:3, :3] - np.eye(3)).max() for r in results]
    assert max(rigid) < 1e-9  # chained poses stay rigid (colde_core.geometry.orthonormalize)


def test_state_round_trip_continues_the_same_map(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    with Reconstruction(seq.intrinsics, gt_config(), background=False) as a:
        for i in range(20):
            a.step(seq[i])
        state = a.state()
        mesh_a = a.finish()
    with Reconstruction(seq.intrinsics, gt_config(), background=False) as b:
        b.restore(state)
        restored = b.finish()
        assert len(restored.triangles) == pytest.approx(len(mesh_a.triangles), rel=0.01)
        assert b.frames == list(range(20)) and b.counts["tracked"] == 20
        assert b.step(seq[20]).status == "tracked"


def test_a_dead_mesher_process_falls_back_to_inline_meshing(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = gt_config()
    cfg.holes.interval_s = 0.0
    with Reconstruction(seq.intrinsics, cfg, background=True) as recon:
        for i in range(10):
            recon.step(seq[i])
        recon.mesher.wait(60)
        recon.mesher._proc.kill()
        recon.mesher._proc.join(10)
        for i in range(10, len(seq)):
            assert recon.step(seq[i]).status == "tracked"
        update = recon.finish()
    assert "meshing inline" in (recon.mesher.error or "") or recon.mesher._state is not None
    assert len(update.triangles) > 1000


def test_segments_share_one_block_budget(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = gt_config()
    cfg.volume.max_blocks = 400
    cfg.tracker.max_lost = 0
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        for i in range(len(seq)):
            recon.step(seq[i])
            recon._integrate(
                i, seq[i].depth_mm, seq[i].rgb, seq[i].T_world_cam, new_segment=True
            )  # force a segment a frame
        assert sum(v.blocks for v in recon.volumes) <= 400


@pytest.mark.parametrize("ratio, kept", [(1.2, True), (5.0, False)])
def test_a_models_typical_depth_scale_is_kept_and_the_map_is_allocated_at_the_first_frame(
    phantom_seq, tiny_model, ratio, kept
):
    from colde_core.inference import ModelFolder

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    model = ModelFolder(tiny_model)
    first_median = float(np.median(model.predict(seq[0].rgb)[0]))
    model.meta["depth_median"] = first_median * ratio
    cfg = ReconConfig()
    cfg.volume.max_blocks = 2000
    with Reconstruction(seq.intrinsics, cfg, model=model, background=False) as recon:
        assert not recon.volumes and recon.scale == pytest.approx(first_median * ratio)  # an idle session holds no map
        assert recon.step(seq[0]).status == "tracked"
        assert len(recon.volumes) == 1 and recon.volumes[0].voxel == pytest.approx(cfg.volume.voxel_rel * recon.scale)
        if kept:  # within a factor 2 of the first frame: that scale is used
            assert recon.scale == pytest.approx(first_median * ratio)
        else:  # far off: the first frame sets the scale, as without a typical depth
            assert recon.scale == pytest.approx(first_median, rel=1e-4)


def test_network_depth_with_ground_truth_poses_is_put_in_mm_by_one_factor(phantom_seq, tiny_model):
    from colde_core.inference import ModelFolder

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    model = ModelFolder(tiny_model)
    raw = [model.predict(seq[i].rgb)[0] for i in range(3)]
    factor = np.median(seq[0].depth_mm[seq[0].depth_mm > 0]) / np.median(raw[0])
    cfg = ReconConfig(depth_source="model", pose_source="gt")
    cfg.volume.max_blocks = 2000
    with Reconstruction(seq.intrinsics, cfg, model=model, background=False) as recon:
        results = [recon.step(seq[i]) for i in range(3)]
        assert recon.depth_scale.mm_per_unit == pytest.approx(factor, rel=0.05)
        # one factor for the session, fixed by the first frame, not re-fitted per frame
        for r, d in zip(results, raw):
            kept = r.depth > 0  # less the odd washed-white pixel the frame check leaves out
            assert r.status == "tracked" and kept.mean() > 0.99
            assert np.allclose(r.depth[kept], d[kept] * recon.depth_scale.mm_per_unit, rtol=1e-5)
        assert recon.scale == pytest.approx(np.median(results[0].depth), rel=1e-3)
    no_truth = replace(seq[0], depth_mm=None)
    with Reconstruction(seq.intrinsics, cfg, model=model, background=False) as recon:
        first = recon.step(no_truth)
    assert first.status == "rejected" and "needs ground-truth depth" in first.error
    # a lens narrowed to the centre of its view: the factor is read from the true depth of the
    # same (undistorted) pixels, not of the whole raw frame
    from colde_core.types import Distortion, Intrinsics

    lens = Intrinsics(
        seq.intrinsics.width, seq.intrinsics.height, seq.intrinsics.K, Distortion("opencv", (-0.3, 0.08, 0.0, 0.0, 0.0))
    )
    with Reconstruction(lens, replace(cfg, max_fov_deg=70.0), model=model, background=False) as recon:
        recon.step(seq[0])
        truth = recon.camera.undistort(seq[0].depth_mm, nearest=True)
        pred = model.predict(recon.camera.prepare(seq[0].rgb))[0]
        ok = truth > 0
        assert recon.depth_scale.mm_per_unit == pytest.approx(np.median(truth[ok]) / np.median(pred[ok]), rel=0.02)
        whole = np.median(seq[0].depth_mm[seq[0].depth_mm > 0]) / np.median(pred)
        assert abs(recon.depth_scale.mm_per_unit / whole - 1) > 0.05  # (what the raw frame's truth gave)


def test_network_depth_is_raised_to_the_models_depth_power(phantom_seq, tiny_model):
    """The model's ``depth_power`` (model.json) undoes its depth compression about its typical
    depth; the config can override it; ground-truth depth is left as it is."""
    from colde_core.inference import ModelFolder

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    model = ModelFolder(tiny_model)
    raw = model.predict(seq[0].rgb)[0]
    m = float(np.median(raw))
    model.meta.update(depth_median=m, depth_power=1.5)

    def first_depth(**settings):
        cfg = replace(ReconConfig(), **settings)
        cfg.volume = replace(cfg.volume, max_blocks=2000)
        cfg.quality = replace(cfg.quality, mask_pixels=False)  # the depth as computed, every pixel
        with Reconstruction(
            seq.intrinsics, cfg, model=model if cfg.depth_source == "model" else None, background=False
        ) as recon:
            return recon.step(seq[0]).depth

    expanded = first_depth()
    assert np.allclose(expanded, m * (raw / m) ** 1.5, rtol=1e-5)
    near, far = raw < np.percentile(raw, 10), raw > np.percentile(raw, 90)
    assert (expanded[near] < raw[near]).all() and (expanded[far] > raw[far]).all()  # spread out about m
    assert np.allclose(first_depth(depth_power=1.0), raw)  # the config overrides the model's
    assert np.allclose(first_depth(depth_source="gt", pose_source="gt"), seq[0].depth_mm)
    with pytest.raises(ValueError, match="depth_power must be positive"):
        first_depth(depth_power=0.0)
    model.meta["depth_power"] = "1.07"
    with pytest.raises(ValueError, match="model.json: depth_power must be a positive number, got '1.07'"):
        first_depth()
    from fusion.config import config_from_dict

    assert (
        config_from_dict({"depth_power": 1}).depth_power == 1.0
        and config_from_dict({"depth_power": None}).depth_power is None
    )
    for bad in ("1.07", True):  # e.g. --set depth_power=abc, or JSON true: a number or null only
        with pytest.raises(ValueError, match="config.depth_power: expected a number or null"):
            config_from_dict({"depth_power": bad})


def wobbling_run(phantom_seq, **tracker):
    """15 frames of ground-truth depth times a random factor per frame (standing in for the
    network's wobbling depth scale), the true relative motion standing in for PoseNet's guess,
    through the frame tracker: (results, kept scale per frame, wobble, sequence)."""
    from colde_core.geometry import invert_pose

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    wobble = np.r_[1.0, np.random.default_rng(0).uniform(0.92, 1.08, 14)]
    frames = [replace(seq[i], depth_mm=seq[i].depth_mm * wobble[i]) for i in range(15)]
    cfg = ReconConfig(depth_source="gt", pose_source="track")
    cfg.tracker = replace(
        cfg.tracker, method="frame", stride=2, **tracker
    )  # stride 2: 80 x 64 points; at 4 ICP itself slid 0.2 mm a frame on this small clip
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        recon.preparer.relative_motion = lambda f, rgb: (
            None if f.index == 0 else invert_pose(seq[f.index].T_world_cam) @ seq[f.index - 1].T_world_cam
        )
        results = [recon.step(f) for f in frames]
    kept = np.array([np.median(r.depth[r.depth > 0] / seq[r.index].depth_mm[r.depth > 0]) for r in results])
    return results, kept, wobble, seq


@pytest.mark.parametrize("anchor", [0.0, 0.3])
def test_frame_tracker_absorbs_a_wobbling_depth_scale(phantom_seq, anchor):
    """The frame tracker scales each frame's depth to the previous frame's before ICP and
    integrates it so scaled; ``scale_anchor`` lets that much of the network's own scale
    through, so that a chain of ratios cannot drift away."""
    from colde_core.geometry import invert_pose

    # ICP: on exact depth it holds the path within 5%; the default odometry drifts there (the
    # phantom's light moves with the camera, so the wall's brightness does too; docs/model-card.md)
    # every frame a keyframe, so each frame's scale follows the one before (the recurrence below)
    results, kept, wobble, seq = wobbling_run(
        phantom_seq, scale_anchor=anchor, aligner="icp", gain_passes=1, keyframe_every=1
    )
    assert [r.status for r in results] == ["tracked"] * 15
    assert np.abs(np.diff(wobble)).max() > 0.1  # the raw depth scale jumps by more than 10% between frames
    assert np.allclose([r.track.depth_gain for r in results], kept / wobble, rtol=1e-3)
    # kept scale = the network's own ^ anchor x the previous frame's kept scale ^ (1 - anchor)
    assert np.allclose(kept[1:], wobble[1:] ** anchor * kept[:-1] ** (1 - anchor), rtol=0.005)
    if anchor == 0:
        assert np.abs(kept - 1).max() < 0.01  # the integrated depth stays within 1% of the first frame's
        G0 = seq[0].T_world_cam
        moved = np.linalg.norm((invert_pose(G0) @ seq[14].T_world_cam)[:3, 3])
        errors = [
            np.linalg.norm(r.T_world_cam[:3, 3] - (invert_pose(G0) @ seq[r.index].T_world_cam)[:3, 3]) for r in results
        ]
        assert moved > 3.0 and max(errors) < 0.05 * moved
    else:
        assert np.std(np.log(kept)) < 0.5 * np.std(np.log(wobble))  # mostly absorbed, a share let through
    results, kept, _, _ = wobbling_run(
        phantom_seq, scale_anchor=anchor
    )  # the defaults (odometry, two gain passes) absorb it too
    assert [r.status for r in results] == ["tracked"] * 15
    assert np.std(np.log(kept)) < (0.1 if anchor == 0 else 0.5) * np.std(np.log(wobble))


def test_frame_tracker_can_run_icp_on_every_nth_frame_only(phantom_seq):
    results, kept, _, _ = wobbling_run(phantom_seq, icp_every=3, scale_anchor=0.0)
    assert [r.status for r in results] == ["tracked"] * 15
    assert [i for i, r in enumerate(results) if r.track.refined] == [3, 6, 9, 12]
    assert np.abs(kept - 1).max() < 0.01  # the frames between are rescaled too (to the last ICP frame)
    from fusion.config import config_from_dict

    with pytest.raises(ValueError, match="tracker.icp_every must be at least 1, got 0"):
        config_from_dict({"tracker": {"icp_every": 0}})


def test_the_frame_tracker_takes_a_new_keyframe_every_nth_aligned_frame(phantom_seq):
    """``keyframe_every`` 2 (the default): frames 1 and 2 both align to frame 0, frame 2 becomes
    the keyframe, frames 3 and 4 align to it; the poses stay on the true path. After a gap the
    last tracked frame is the keyframe."""
    from colde_core.geometry import invert_pose
    from fusion.config import TrackerConfig, VolumeConfig, config_from_dict
    from fusion.tracking import TRACKED, make_tracker
    from fusion.volume import TSDFVolume

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    assert TrackerConfig().keyframe_every == 2
    tracker = make_tracker(TrackerConfig(method="frame", revisit=False, aligner="icp"), seq.intrinsics, scale)
    G0 = invert_pose(seq[0].T_world_cam)
    keyframes = []
    for i in range(5):
        truth = G0 @ seq[i].T_world_cam
        r = tracker.track(seq[i].depth_mm, seq[i].rgb, truth, volume)
        assert r.state == TRACKED
        assert np.linalg.norm(r.T_world_cam[:3, 3] - truth[:3, 3]) < 0.02 * scale
        tracker.accept(seq[i].depth_mm, seq[i].rgb, r.T_world_cam, r, volume)
        keyframes.append(tracker.keyframe)  # the objects themselves: an id() can be reused once freed
    assert [next(j for j, k in enumerate(keyframes) if k is key) for key in keyframes] == [0, 0, 2, 2, 4]
    # frames passed over (skipped, lost): the next frame aligns to the last tracked one, frame 5
    r = tracker.track(seq[5].depth_mm, seq[5].rgb, G0 @ seq[5].T_world_cam, volume)
    tracker.accept(seq[5].depth_mm, seq[5].rgb, r.T_world_cam, r, volume)
    assert tracker.keyframe is keyframes[4]
    tracker.gap()
    assert np.array_equal(tracker.keyframe.T_world_cam, r.T_world_cam)
    with pytest.raises(ValueError, match="tracker.keyframe_every must be a whole number of at least 1, got 0"):
        config_from_dict({"tracker": {"keyframe_every": 0}})


def test_the_frame_after_a_gap_runs_the_gap_iterations(phantom_seq, monkeypatch):
    """``tracker.odometry_iterations_gap``: the first frame aligned after a gap (frames answered
    light, skipped or lost) runs the odometry with the gap's iteration counts, its guess being
    PoseNet's motion chained across the gap; the frame after it runs the usual ones again."""
    import open3d as o3d

    from colde_core.geometry import invert_pose
    from fusion.config import TrackerConfig, VolumeConfig, config_from_dict
    from fusion.tracking import TRACKED, make_tracker
    from fusion.volume import TSDFVolume

    odo = o3d.t.pipelines.odometry
    criteria, used = odo.OdometryConvergenceCriteria, []
    monkeypatch.setattr(odo, "OdometryConvergenceCriteria", lambda it: used.append(it) or criteria(it))
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    cfg = TrackerConfig(method="frame", revisit=False, odometry_iterations=(7, 3), odometry_iterations_gap=(13, 6))
    tracker = make_tracker(cfg, seq.intrinsics, scale)
    G0 = invert_pose(seq[0].T_world_cam)
    per_frame = []
    for i in (0, 1, 2, 5, 6):
        if i == 5:
            tracker.gap()  # frames 3 and 4 passed over
        used.clear()
        r = tracker.track(seq[i].depth_mm, seq[i].rgb, G0 @ seq[i].T_world_cam, volume)
        assert r.state == TRACKED
        tracker.accept(seq[i].depth_mm, seq[i].rgb, r.T_world_cam, r, volume)
        per_frame.append(list(used))
    usual, after_gap = [7, 3] * cfg.gain_passes, [13, 6] * cfg.gain_passes  # an alignment per gain pass
    assert per_frame == [[], usual, usual, after_gap, usual]  # frame 0 has no keyframe to align to
    with pytest.raises(ValueError, match="tracker.odometry_iterations_gap must be a list of iteration counts"):
        config_from_dict({"tracker": {"odometry_iterations_gap": []}})


@pytest.mark.parametrize("rekey", [True, False])
def test_a_frame_that_cannot_be_aligned_becomes_the_target_at_its_guess(phantom_seq, rekey):
    """``tracker.rekey_on_loss``: the next frames align to the lost frame where PoseNet's chain put
    it, not to the last tracked frame, which falls further behind with every lost frame."""
    from colde_core.geometry import invert_pose
    from fusion.config import TrackerConfig, VolumeConfig
    from fusion.tracking import LOST, make_tracker
    from fusion.volume import TSDFVolume

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    tracker = make_tracker(TrackerConfig(method="frame", revisit=False, rekey_on_loss=rekey), seq.intrinsics, scale)
    G0 = invert_pose(seq[0].T_world_cam)
    for i in range(3):
        r = tracker.track(seq[i].depth_mm, seq[i].rgb, G0 @ seq[i].T_world_cam, volume)
        tracker.accept(seq[i].depth_mm, seq[i].rgb, r.T_world_cam, r, volume)
    last = r.T_world_cam
    rng = np.random.default_rng(0)  # a frame of nothing the map holds: noise on a near, tilted plane
    ramp = np.linspace(0.2, 0.6, seq.intrinsics.width, dtype=np.float32)[None] * scale
    junk = np.repeat(ramp, seq.intrinsics.height, 0)
    noise = rng.integers(0, 255, seq[3].rgb.shape, dtype=np.uint8)
    guess = G0 @ seq[3].T_world_cam
    r = tracker.track(junk, noise, guess, volume)
    assert r.state == LOST and r.refined
    expected = guess if rekey else last
    assert np.allclose(tracker.keyframe.T_world_cam, expected)


def test_the_view_angle_limit_applies_to_network_depth_only(phantom_seq, tiny_model):
    """Ground-truth depth is fused whole; the network's depth loses the pixels whose surface its
    view ray meets more obliquely than ``volume.max_view_angle_deg``."""
    from colde_core.inference import ModelFolder

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    model = ModelFolder(tiny_model)

    def blocks(depth_source, limit):
        cfg = ReconConfig(depth_source=depth_source, pose_source="gt")
        cfg.volume = replace(cfg.volume, max_blocks=4000, max_view_angle_deg=limit)
        with Reconstruction(
            seq.intrinsics, cfg, model=model if depth_source == "model" else None, background=False
        ) as recon:
            for i in range(3):
                recon.step(seq[i])
            assert cfg.volume.max_view_angle_deg == limit  # the caller's config is left as it was
            return recon.volumes[0].blocks

    assert blocks("gt", 45.0) == blocks("gt", None)
    whole, limited = blocks("model", None), blocks("model", 20.0)
    assert 0 < limited < 0.9 * whole
    from fusion.config import config_from_dict

    assert (
        config_from_dict({"volume": {"max_view_angle_deg": None}}).volume.max_view_angle_deg is None
    )  # JSON null: off
    assert config_from_dict({"volume": {"max_view_angle_deg": 60}}).volume.max_view_angle_deg == 60.0
    for bad, message in (
        ({"max_view_angle_deg": 120}, "in \\(0, 90\\]"),
        ({"voxel_rel": None}, "expected a number, got None"),
        ({"slope_px": 0}, "at least 1"),
    ):
        with pytest.raises(ValueError, match=message):
            config_from_dict({"volume": bad})


def test_nothing_outside_the_field_of_view_mask_is_used(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cam = seq.intrinsics
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    inside = (u - cam.cx) ** 2 + (v - cam.cy) ** 2 <= (0.4 * cam.width) ** 2
    cfg = ReconConfig(depth_source="gt", pose_source="gt")
    cfg.volume.max_blocks = 4000
    with Reconstruction(cam, cfg, background=False, mask=inside) as recon:
        results = [recon.step(seq[i]) for i in range(4)]
        assert all(r.status == "tracked" for r in results)
        for r in results:
            assert (r.depth[~inside] == 0).all() and (r.depth[inside] > 0).mean() > 0.9
        # every fused surface point lies on a ray through the mask
        pts = recon.volumes[0].grid.extract_point_cloud().point.positions.numpy()
        T = np.linalg.inv(seq[3].T_world_cam)
        cam_pts = pts @ T[:3, :3].T + T[:3, 3]
        front = cam_pts[:, 2] > 1.0
        uv = cam_pts[front, :2] / cam_pts[front, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        ui, vi = uv[ok].astype(int).T
        assert inside[vi, ui].mean() > 0.97  # (points fused from earlier frames may project a little outside)


def test_the_tracker_leaves_out_a_band_along_the_field_of_views_edge(phantom_seq):
    """``tracker.fov_margin_rel``: the border's dark blend and a video's ringing along it are not
    aligned to (the map still fuses up to the mask's edge)."""
    path, _, _ = phantom_seq
    cam = open_sequence(path).intrinsics
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    radius = np.hypot(u - cam.cx, v - cam.cy)
    inside = radius <= 0.45 * cam.width
    depth = np.where(inside, np.float32(20.0), np.float32(0.0))
    margin = round(ReconConfig().tracker.fov_margin_rel * cam.width)
    assert margin >= 4
    with Reconstruction(cam, ReconConfig(depth_source="gt"), background=False, mask=inside) as recon:
        tracked = recon._for_tracker(depth)
    rim = radius > 0.45 * cam.width - margin + 1
    assert rim[0].sum() < cam.width  # the circle runs off the frame's top edge
    away = (u > margin + 1) & (u < cam.width - margin - 2) & (v > margin + 1) & (v < cam.height - margin - 2)
    assert (tracked[rim & away] == 0).all() and (tracked[~inside] == 0).all()
    assert (tracked[radius < 0.45 * cam.width - margin - 1] == 20.0).all()  # the frame's own edge cuts nothing
    cfg = ReconConfig(depth_source="gt")
    cfg.tracker.fov_margin_rel = 0.0
    with Reconstruction(cam, cfg, background=False, mask=inside) as recon:
        assert np.array_equal(recon._for_tracker(depth), depth)


def test_pixels_under_water_are_not_fused_and_a_frame_under_water_is_skipped(phantom_seq):
    """Bubbles over a little of a frame (under ``quality.max_washed`` of the view): the frame
    passes and their pixels' depth is dropped before tracking and fusion. Over more of it, the
    frame is skipped, its reason said, and the next frame tracks."""
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    frame = seq[1]
    rgb = frame.rgb.copy()
    rgb[:, :6] = 235  # a white, flat sheet down the left edge: 3.75% of the view
    sheet = frame.rgb.copy()
    sheet[:, :40] = 235  # over the left quarter
    with Reconstruction(seq.intrinsics, gt_config(), background=False) as recon:
        recon.step(seq[0])
        r = recon.step(replace(frame, rgb=rgb))
        under = recon.step(replace(seq[2], rgb=sheet))
        after = recon.step(seq[3])
    assert r.status == "tracked"
    assert (r.depth[:, :4] == 0).all() and (r.depth[:, 10:] > 0).mean() > 0.9
    assert under.status == "skipped" and re.search(r"under water: 2[3-5]% of the view washed white > 5%", under.error)
    assert after.status == "tracked"


def test_a_plain_mp4_with_a_border_an_overlay_and_red_outs_runs_and_says_what_it_skipped(tmp_path, tiny_model):
    """An ordinary recording: an MP4, a round black border, a burnt-in clock, the tip against the
    wall for three frames, no camera.json. The field of view and the overlay are found from the
    video, nothing outside them is fused, and the red-out frames are listed with their reason."""
    import cv2

    from colde_core.phantom.simulate import PhantomConfig, build_phantom

    cfg, _ = PhantomConfig(
        seed=5,
        frames=24,
        width=160,
        height=128,
        overrides={
            "appearance.border": 0.9,
            "appearance.overlay": True,
            "appearance.contact_every": 12,
            "appearance.contact_frames": 3,
        },
    ).styled()
    phantom = build_phantom(cfg)
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 20.0, (160, 128))
    for i in range(24):
        writer.write(cv2.cvtColor(phantom.render_frame(i)[0].rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    out = tmp_path / "recon"
    run = subprocess.run(
        [BIN / "colde-reconstruct", str(video), "--out", str(out), "--model", str(tiny_model), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert "found from the video: circle" in run.stderr
    assert "skipped 3 frames: red-out" in run.stdout and "frames 12, 13, 14" in run.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["skipped"] == 3 and summary["field_of_view"].startswith("found from the video")


def deferred_run(phantom_seq, wait: bool):
    """wobbling_run's 15 frames through a deferred Reconstruction (answers now, the refiner
    behind them); ``wait``: let the refiner finish each frame before the next one arrives; else
    it is held while three frames arrive (as when it falls behind), then let go. PoseNet's motion
    (``live_motion`` "posenet") comes from the truth, so that the refiner's guesses are offline's."""
    import threading

    from colde_core.geometry import invert_pose

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    wobble = np.r_[1.0, np.random.default_rng(0).uniform(0.92, 1.08, 14)]
    frames = [replace(seq[i], depth_mm=seq[i].depth_mm * wobble[i]) for i in range(15)]
    cfg = ReconConfig(depth_source="gt", pose_source="track", deferred=True, live_motion="posenet")
    # ICP, as wobbling_run's reference: its result repeats bit for bit, the odometry's (parallel
    # reductions in Open3D) only to about 0.01 mm, and on exact depth ICP holds the path better
    cfg.tracker = replace(cfg.tracker, method="frame", stride=2, scale_anchor=0.0, aligner="icp")
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        recon.preparer.relative_motion = lambda f, rgb: (
            None if f.index == 0 else invert_pose(seq[f.index].T_world_cam) @ seq[f.index - 1].T_world_cam
        )
        gate = threading.Semaphore(0 if not wait else 1000)
        refine = recon.refiner._fuse
        recon.refiner._fuse = lambda p: (gate.acquire(), refine(p))
        answers, behind = [], []
        for k, f in enumerate(frames):
            answers.append(recon.step(f))
            if not wait:  # the refiner takes the first waiting frame and is held there
                deadline = time.time() + 5
                while not recon.refiner.busy and time.time() < deadline:
                    time.sleep(0.001)
            behind.append(recon.behind())
            if wait or k % 3 == 0:
                while not recon.refiner.drain(0.05):
                    gate.release()
                while not wait and gate.acquire(blocking=False):
                    pass  # held again for the next three
        gate.release(1000)
        recon.finish()
        behind.append(recon.behind(coming=1))
        return answers, list(recon.frames), list(recon.poses), recon.refiner, seq, behind


def test_deferred_answers_at_once_and_the_refiner_makes_the_offline_map(phantom_seq):
    """Deferred (the live service): every frame is answered with PoseNet's motion chained on the
    newest refined pose; the refiner then tracks and fuses as offline. When it keeps up, its
    trajectory is the offline one, pose for pose."""
    results, _, _, _ = wobbling_run(phantom_seq, scale_anchor=0.0, aligner="icp")
    answers, frames, poses, refiner, seq, _ = deferred_run(phantom_seq, wait=True)
    assert [a.status for a in answers] == ["tracked"] * 15 and all(not a.track.refined for a in answers)
    assert frames == list(range(15)) and refiner.refined == 15 and refiner.passed_over == 0
    assert max(np.abs(P - r.T_world_cam).max() for P, r in zip(poses, results)) < 1e-6  # mm: the same computation
    # the answers follow the refined poses: each is PoseNet's step from the previous frame's refined pose
    from colde_core.geometry import invert_pose

    for k in range(1, 15):
        step = invert_pose(seq[k].T_world_cam) @ seq[k - 1].T_world_cam
        assert np.abs(answers[k].T_world_cam - poses[k - 1] @ invert_pose(step)).max() < 1e-6


def test_mapping_says_whether_the_refiner_has_a_frame_with_depth(phantom_seq):
    """``Reconstruction.mapping`` (``FramePipeline``'s ``mapping``): false while the refiner holds no
    frame with depth and none is on its way, so the next frame is prepared in full; true while one
    is on its way (``coming``) or being refined."""
    import threading

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = ReconConfig(depth_source="gt", pose_source="track", deferred=True)
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        assert (recon.mapping(), recon.mapping(coming=1)) == (False, True)
        gate, refine = threading.Event(), recon.refiner._fuse
        recon.refiner._fuse = lambda p: (gate.wait(5), refine(p))
        recon.step(seq[0])
        deadline = time.time() + 5
        while not recon.refiner.busy and time.time() < deadline:
            time.sleep(0.001)
        assert recon.mapping()  # frame 0 in the refiner's hands
        gate.set()
        assert recon.refiner.drain(10) and not recon.mapping()


def test_a_refiner_that_falls_behind_passes_frames_over_and_keeps_their_motion(phantom_seq):
    """Frames that arrive while the refiner is busy are not fused; their PoseNet motions are
    chained into the newest frame's guess, so the refined poses stay on the true path."""
    from colde_core.geometry import invert_pose

    answers, frames, poses, refiner, seq, behind = deferred_run(phantom_seq, wait=False)
    assert refiner.refined + refiner.passed_over == 15 and refiner.refined == len(frames) and refiner.errors == 0
    # behind: a frame waits for the held refiner (the service then prepares no new one); not
    # while the refiner holds the only frame, nor once it is let go
    assert behind[:4] == [False, False, True, True] and not behind[-1]
    assert refiner.passed_over >= 4  # of every three frames that arrived while it was held, at most two were refined
    assert frames[0] == 0 and frames == sorted(frames)
    G0 = seq[0].T_world_cam
    moved = np.linalg.norm((invert_pose(G0) @ seq[14].T_world_cam)[:3, 3])
    errors = [np.linalg.norm(P[:3, 3] - (invert_pose(G0) @ seq[i].T_world_cam)[:3, 3]) for i, P in zip(frames, poses)]
    assert max(errors) < 0.05 * moved
    assert [a.status for a in answers] == ["tracked"] * 15


def posenet_from_truth(recon, seq, asked: list | None = None) -> None:
    """``recon``'s PoseNet replaced by the true relative motion of ``seq`` (None for frame 0); the
    frame indices it is asked for are appended to ``asked`` when given."""
    from types import SimpleNamespace

    from colde_core.geometry import invert_pose

    def motion(frame, rgb):
        if asked is not None:
            asked.append(frame.index)
        return (
            None if frame.index == 0 else invert_pose(seq[frame.index].T_world_cam) @ seq[frame.index - 1].T_world_cam
        )

    recon.preparer.model = SimpleNamespace(pose_session=object())
    recon.preparer.relative_motion = motion


def test_light_frames_are_answered_from_posenet_and_chained_into_the_refined_ones(phantom_seq):
    """The live service's frames prepared while the refiner was behind carry PoseNet's motion and no
    depth: answered tracked at once, never fused, their motion chained into the next refined frame."""

    from colde_core.geometry import invert_pose
    from fusion.live import LIGHT_REASON

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = ReconConfig(depth_source="gt", pose_source="track", deferred=True, live_motion="posenet")
    cfg.tracker = replace(cfg.tracker, method="frame", stride=2, scale_anchor=0.0, aligner="icp")
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        posenet_from_truth(recon, seq)  # PoseNet's motion comes from the truth
        answers, light = [], []
        for k in range(15):
            frame = seq[k] if k != 13 else replace(seq[k], rgb=np.ascontiguousarray(seq[k].rgb[::-1]))  # a jump
            p = recon.prepare(frame, light=k % 3 != 0)  # two of every three light (not the first: no depth yet)
            light.append(p.light)
            answers.append(recon.fuse(p))
            recon.refiner.drain(30)
        recon.finish()
        frames, poses = list(recon.frames), list(recon.poses)
        refined = recon.refiner.refined
    assert light == [k % 3 != 0 for k in range(15)]
    # frame 13's image is not what its motion makes of frame 12's: lost, though it had no depth of its own
    assert [a.status for a in answers] == ["tracked"] * 13 + ["lost", "tracked"]
    assert "does not explain the image" in answers[13].error
    light_answers = [(a.error == LIGHT_REASON) == light[k] for k, a in enumerate(answers) if k != 13]
    assert all(light_answers) and all((a.depth is None) == light[k] for k, a in enumerate(answers))
    # the light frames were never fused, but the last: at the end its depth is computed, so the
    # frames after the last one with depth (13 and 14) reach the map, chained into it
    assert frames == [0, 3, 6, 9, 12, 14] and refined == 6
    G0 = seq[0].T_world_cam
    for i, P in zip(frames, poses):  # three frames' motion chained into each refined one's guess
        truth = invert_pose(G0) @ seq[i].T_world_cam
        assert np.linalg.norm(P[:3, 3] - truth[:3, 3]) < 0.5  # mm


def test_frames_take_the_direct_motion_without_posenet(phantom_seq):
    """``live_motion`` "direct" (the default), the depth before the answer (``live_depth`` "inline"):
    once a frame with depth was answered tracked, every frame's motion is found by aligning the last
    frame with depth onto it, PoseNet runs for the first frame alone, and the chained answers stay on
    the truth."""

    from colde_core.geometry import invert_pose

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = ReconConfig(depth_source="gt", pose_source="track", deferred=True, live_depth="inline")
    cfg.tracker = replace(cfg.tracker, method="frame", stride=2, scale_anchor=0.0, aligner="icp")
    posenet = []
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        posenet_from_truth(recon, seq, asked=posenet)
        answers, light = [], []
        for k in range(15):
            p = recon.prepare(seq[k], light=k % 3 != 0)
            light.append(p.light)
            answers.append(recon.fuse(p))
            recon.refiner.drain(30)
        recon.finish()
        answered = {a.index: a.T_world_cam for a in answers}
    assert light == [k % 3 != 0 for k in range(15)]
    assert posenet == [0]  # nothing tracked before it
    assert [a.status for a in answers] == ["tracked"] * 15
    G0 = seq[0].T_world_cam
    for k in range(1, 15):  # its direct motion on the frame with depth before it
        truth, base = (invert_pose(G0) @ seq[i].T_world_cam for i in (k, k - (k % 3 or 3)))
        since = np.linalg.norm(truth[:3, 3] - base[:3, 3])  # the error of no motion at all
        assert np.linalg.norm(answered[k][:3, 3] - truth[:3, 3]) < 0.5 * since, k


def test_frames_are_answered_before_their_depth_and_mapped_from_the_depth_behind(phantom_seq):
    """``live_depth`` "behind" (the default): after the first frame, every frame is answered from its
    direct motion before any depth of its own; its depth is then computed on the depth thread, and it
    is refined and fused from that depth and is the next answer's reference."""
    import threading

    from colde_core.geometry import invert_pose

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = ReconConfig(depth_source="gt", pose_source="track", deferred=True)
    cfg.tracker = replace(cfg.tracker, method="frame", stride=2, scale_anchor=0.0, aligner="icp")
    posenet, depth_threads = [], []
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        posenet_from_truth(recon, seq, asked=posenet)
        depth = recon.preparer.depth
        recon.preparer.depth = lambda *a: depth_threads.append(threading.current_thread().name) or depth(*a)
        answers, behind = [], []
        for k in range(15):
            p = recon.prepare(seq[k])
            behind.append(p.behind)
            answers.append(recon.fuse(p))
            recon.live.behind.drain(30)  # each frame's depth in before the next frame: the order is fixed
            recon.refiner.drain(30)
        recon.finish()
        frames, computed, refined = list(recon.frames), recon.live.behind.computed, recon.refiner.refined
    assert behind == [False] + [True] * 14 and posenet == [0]
    assert depth_threads == ["MainThread"] + ["colde-depth"] * 14
    assert [a.status for a in answers] == ["tracked"] * 15 and all(a.depth is None for a in answers[1:])
    assert computed == 14 and refined == 15 and frames == list(range(15))  # every frame mapped from its depth
    G0 = seq[0].T_world_cam
    for k in range(1, 15):  # its direct motion on the frame before it, whose depth came behind
        truth, base = (invert_pose(G0) @ seq[i].T_world_cam for i in (k, k - 1))
        since = np.linalg.norm(truth[:3, 3] - base[:3, 3])  # the error of no motion at all
        assert np.linalg.norm(answered_pose(answers, k)[:3, 3] - truth[:3, 3]) < 0.75 * since, k  # 0.2-0.65 seen


@contextmanager
def depth_held_on_frame_10(phantom_seq):
    """A live session (``live_depth`` "behind", the true depth, PoseNet's motion from the truth, the
    frame tracker) with frames 0-14 sent: 0-9 each mapped before the next, then the depth thread held
    on frame 10 (until ``gate`` is set), so 11-14 are answered from their motion alone. Yields
    ``(recon, seq, gate)``."""
    import threading

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = ReconConfig(depth_source="gt", pose_source="track", deferred=True)
    cfg.tracker = replace(cfg.tracker, method="frame", stride=2, scale_anchor=0.0, aligner="icp")
    gate = threading.Event()
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        posenet_from_truth(recon, seq)  # PoseNet's motion comes from the truth
        depth = recon.preparer.depth
        recon.preparer.depth = lambda frame, *a: (frame.index != 10 or gate.wait(30)) and depth(frame, *a)
        for k in range(15):
            recon.fuse(recon.prepare(seq[k]))
            if k < 10:
                recon.live.behind.drain(30)
                recon.refiner.drain(30)
        try:
            yield recon, seq, gate
        finally:
            gate.set()  # a failed assertion must not leave the depth thread held


def test_the_frames_after_the_last_depth_reach_the_map_when_the_stream_ends(phantom_seq):
    """``live_depth`` "behind": while the depth thread is held on frame 10, frames 11-14 are answered
    from their motion alone and none has depth. When the stream ends, the newest of them has its
    depth computed and is refined, the others' motions chained into it: the map reaches the last
    frame, on the true path."""
    from colde_core.geometry import invert_pose

    with depth_held_on_frame_10(phantom_seq) as (recon, seq, gate):
        assert recon.refiner.tail().frame.index == 14 and recon.live.behind.computed == 9
        gate.set()
        recon.finish()
        frames, poses = list(recon.frames), list(recon.poses)
        computed, passed_over = recon.live.behind.computed, recon.refiner.passed_over
    assert frames == list(range(11)) + [14] and computed == 11 and passed_over == 3
    G0 = seq[0].T_world_cam
    truth = invert_pose(G0) @ seq[14].T_world_cam
    assert np.linalg.norm(poses[-1][:3, 3] - truth[:3, 3]) < 0.5  # mm


def test_a_paused_stream_maps_its_last_frames_without_waiting_for_the_next(phantom_seq, monkeypatch):
    """``live_depth`` "behind": frames 11-14 come while the depth thread is held, so none has depth.
    The stream then pauses: no frame for ``PAUSE_S``. Between frames (``refresh``, as the service
    calls it while no frame comes) the newest has its depth computed and is refined, before any
    frame follows and before the stream ends; not sooner than the pause."""
    import fusion.live
    from colde_core.geometry import invert_pose

    monkeypatch.setattr(fusion.live, "PAUSE_S", 60.0)
    with depth_held_on_frame_10(phantom_seq) as (recon, seq, gate):
        gate.set()
        recon.live.behind.drain(30)
        recon.refiner.drain(30)
        recon.refresh()  # no pause yet
        before = list(recon.frames)
        monkeypatch.setattr(fusion.live, "PAUSE_S", 0.2)
        time.sleep(0.25)
        recon.refresh()
        recon.live.behind.drain(30)
        recon.refiner.drain(30)
        paused = list(recon.frames)
        recon.refresh()  # nothing left to map: nothing more happens
        computed, refined = recon.live.behind.computed, recon.refiner.refined
        G0 = seq[0].T_world_cam
        error = np.linalg.norm(recon.poses[-1][:3, 3] - (invert_pose(G0) @ seq[14].T_world_cam)[:3, 3])
    assert before == list(range(11)) and paused == list(range(11)) + [14]
    assert computed == 11 and refined == 12 and error < 0.5  # mm


def test_a_paused_streams_last_frame_whose_depth_is_unusable_is_asked_once(phantom_seq, monkeypatch):
    """The newest frame's depth is refused (``FrameError``: no wall shows) while the stream pauses:
    it stays unmapped, and the pause asks for it once, not at every refresh."""

    import fusion.live
    from fusion.frames import FrameError

    monkeypatch.setattr(fusion.live, "PAUSE_S", 0.0)
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = ReconConfig(depth_source="gt", pose_source="track", deferred=True)
    asked = []
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        posenet_from_truth(recon, seq)  # PoseNet's motion comes from the truth
        depth = recon.preparer.depth

        def refused_for_3(frame, *a):
            if frame.index == 3:
                asked.append(frame.index)
                raise FrameError("no wall shows")
            return depth(frame, *a)

        recon.preparer.depth = refused_for_3
        for k in range(4):
            recon.fuse(recon.prepare(seq[k]))
            recon.live.behind.drain(30)
            recon.refiner.drain(30)
        for _ in range(3):
            recon.refresh()
            recon.live.behind.drain(30)
        frames = list(recon.frames)
    assert asked == [3, 3] and frames == [0, 1, 2]  # behind its answer, then once at the pause


def answered_pose(answers, index: int) -> np.ndarray:
    return next(a.T_world_cam for a in answers if a.index == index)


def test_chain_motions_composes_the_passed_over_frames():
    from fusion.reconstruction import Prepared
    from fusion.refiner import chain_motions

    rng = np.random.default_rng(1)

    def motion():
        import cv2

        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rng.normal(0, 0.05, 3))[0]
        T[:3, 3] = rng.normal(0, 1, 3)
        return T

    ms = [motion() for _ in range(3)]
    waiting = [
        Prepared(frame=None, rgb=None, depth=None, T_cur_prev=m, prev_rgb=np.full((2, 2, 3), k, np.uint8))
        for k, m in enumerate(ms)
    ]
    newest = chain_motions(waiting)
    assert np.allclose(newest.T_cur_prev, ms[2] @ ms[1] @ ms[0]) and int(newest.prev_rgb[0, 0, 0]) == 0
    assert chain_motions(waiting[:1]) is waiting[0]
    waiting[1] = replace(waiting[1], T_cur_prev=None)
    assert chain_motions(waiting).T_cur_prev is None  # a frame without PoseNet's motion breaks the chain


def test_a_flickering_light_is_steadied_before_anything_reads_the_frame(phantom_seq):
    """``steady_exposure``: frame-to-frame swings of the light's gain are scaled out of what the
    networks, the tracker and the fusion see; a steady clip passes nearly unchanged."""
    from dataclasses import replace as swap

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    gains = [1.0, 1.15, 0.8, 1.15, 0.8, 1.15, 0.8, 1.0]  # swings the frame check lets through
    flicker = [swap(seq[i], rgb=np.clip(seq[i].rgb * g, 0, 255).astype(np.uint8)) for i, g in enumerate(gains)]

    def brightness(frames, steady):
        cfg = ReconConfig(depth_source="gt", pose_source="gt", steady_exposure=steady)
        with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
            prepared = [recon.prepare(f) for f in frames]
            assert not any(p.skip for p in prepared)
            return np.array([np.median(p.rgb) for p in prepared])

    raw, steadied = brightness(flicker, None), brightness(flicker, 0.2)
    assert np.std(np.diff(np.log(raw))) > 0.2
    assert np.std(np.diff(np.log(steadied))) < 0.2 * np.std(np.diff(np.log(raw)))
    clean = [seq[i] for i in range(len(gains))]
    assert np.allclose(brightness(clean, 0.2), brightness(clean, None), rtol=0.05)


def test_the_tracking_stride_keeps_enough_points_inside_the_field_of_view(phantom_seq):
    from fusion.config import TrackerConfig
    from fusion.tracking import ODOMETRY_WIDTH, TRACKING_WIDTH, make_tracker, tracking_stride

    assert tracking_stride(288, 224) == 4 and tracking_stride(160, 128) == 2  # the sizes it was tuned at
    assert tracking_stride(288, 224, columns=ODOMETRY_WIDTH) == 2  # the frame tracker's odometry: twice as fine
    for w, h in ((288, 224), (160, 128), (640, 480), (1920, 1080)):
        full = (w / tracking_stride(w, h)) * (h / tracking_stride(w, h))
        assert full >= TRACKING_WIDTH * TRACKING_WIDTH * h / w * 0.999
        for view in (0.81, 0.5):
            n = tracking_stride(w, h, view)
            assert view * w * h / n**2 >= TRACKING_WIDTH * TRACKING_WIDTH * h / w * 0.999  # enough inside the view
            assert view * w * h / (n + 1) ** 2 < TRACKING_WIDTH * TRACKING_WIDTH * h / w  # and no more than needed
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    for aligner, columns in (("icp", TRACKING_WIDTH), ("odometry", ODOMETRY_WIDTH)):
        tracker = make_tracker(TrackerConfig(method="frame", aligner=aligner), seq.intrinsics, 20.0, view=0.81)
        assert tracker.stride == tracking_stride(seq.intrinsics.width, seq.intrinsics.height, 0.81, columns)
    assert make_tracker(TrackerConfig(method="keyframe"), seq.intrinsics, 20.0).stride == tracking_stride(
        seq.intrinsics.width, seq.intrinsics.height
    )


def test_a_lens_wider_than_the_model_is_undistorted_to_the_centre_of_its_view():
    """A 140-degree barrel lens is undistorted to a pinhole of max_fov_deg: each pixel of the
    undistorted frame shows the raw pixel its ray projects to through the lens."""
    import cv2

    from colde_core.types import Distortion, Intrinsics
    from fusion.reconstruction import (
        Camera,
        horizontal_fov_deg,
        model_fov_deg,
    )  # (horizontal_fov_deg: colde_core.camera)

    w, h, f = 288, 224, 52.4
    K = np.array([[f, 0, 143.5], [0, f, 111.5], [0, 0, 1.0]])
    coeffs = (-0.3, 0.08, 0.0, 0.0, 0.0)
    lens = Intrinsics(w, h, K, Distortion("opencv", coeffs))
    assert horizontal_fov_deg(w, K) == pytest.approx(
        140.0, abs=0.1
    )  # the frame edge, half a pixel past the last centre
    cam = Camera(lens, np.ones((h, w), bool), max_fov_deg=110.0)
    assert cam.narrowed and cam.fov_deg == pytest.approx(110.0, abs=1e-6)
    assert cam.intrinsics.K[0, 2] == 143.5 and cam.intrinsics.K[0, 0] == pytest.approx(144.0 / np.tan(np.radians(55)))
    # an image holding each raw pixel's own column and row, through the undistortion
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    seen_u, seen_v = cam.undistort(u, nearest=True), cam.undistort(v, nearest=True)
    Kn = cam.intrinsics.K
    rng = np.random.default_rng(0)
    px = rng.uniform([20, 20], [w - 20, h - 20], size=(50, 2))
    rays = np.column_stack([(px - Kn[:2, 2]) / np.diag(Kn)[:2], np.ones(len(px))])
    raw, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.array(coeffs))
    raw = raw.reshape(-1, 2)
    ui, vi = np.round(px).astype(int).T
    assert np.abs(seen_u[vi, ui] - raw[:, 0]).max() < 1.5 and np.abs(seen_v[vi, ui] - raw[:, 1]).max() < 1.5
    assert cam.mask.mean() > 0.99  # the whole narrowed view lies inside the raw frame
    # a lens no wider than the limit keeps its own K, and so does no limit at all
    same = Camera(Intrinsics(w, h, np.array([[100.8, 0, 143.5], [0, 100.8, 111.5], [0, 0, 1.0]])), None, 110.0)
    assert not same.narrowed and same._maps is None
    assert not Camera(lens, None, None).narrowed
    # the limit a model gives: its training camera's field of view

    class Folder:
        meta = {"camera": {"width": 288, "K": [[100.83, 0, 143.5], [0, 100.83, 111.5], [0, 0, 1]]}}

    assert model_fov_deg(Folder()) == pytest.approx(110.0, abs=0.1) and model_fov_deg(None) is None


def test_a_narrowed_view_fuses_the_true_wall(phantom_seq):
    """max_fov_deg on a phantom's true depth: depth, K and the mask all follow the narrowed
    pinhole, so the fused surface lies on the phantom's wall, and the config's value is checked."""
    import open3d as o3d
    import open3d.core as o3c

    from fusion.config import config_from_dict

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    cfg = gt_config(max_fov_deg=60.0)
    cfg.volume.max_blocks = 4000
    with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
        assert recon.camera.narrowed and recon.camera.fov_deg == pytest.approx(60.0)
        results = [recon.step(seq[i]) for i in range(6)]
        update = recon.finish()
    assert all(r.status == "tracked" for r in results)
    gt = o3d.io.read_triangle_mesh(str(path / "mesh.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    dist = scene.compute_distance(o3c.Tensor(update.vertices)).numpy()
    assert len(dist) > 500 and np.median(dist) < 0.5
    assert config_from_dict({"max_fov_deg": "model"}).max_fov_deg == "model"
    assert config_from_dict({"max_fov_deg": 100}).max_fov_deg == 100.0
    for bad in ("wide", 200, True):
        with pytest.raises(ValueError, match="max_fov_deg"):
            config_from_dict({"max_fov_deg": bad})


def test_a_frame_whose_guess_is_far_off_is_aligned_again_from_the_last_tracked_pose(phantom_seq):
    """After frames PoseNet could not read, its guess can be far off: ICP from there is rejected
    (the correction is implausible), and the retry from the keyframe's pose finds the motion. A
    frame that shows much less wall than the keyframe does not replace it."""
    from colde_core.geometry import invert_pose
    from fusion.config import TrackerConfig, VolumeConfig
    from fusion.tracking import LOST, TRACKED, make_tracker
    from fusion.volume import TSDFVolume

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    G0 = invert_pose(seq[0].T_world_cam)
    truth = [G0 @ seq[i].T_world_cam for i in range(3)]
    far = truth[1].copy()
    far[:3, 3] += np.array([0.35, -0.2, 0.25]) * scale  # a guess a third of the lumen off
    states = {}
    for retry in (False, True):
        tracker = make_tracker(TrackerConfig(method="frame", retry_from_keyframe=retry), seq.intrinsics, scale)
        first = tracker.track(seq[0].depth_mm, seq[0].rgb, np.eye(4), volume)
        tracker.accept(seq[0].depth_mm, seq[0].rgb, np.eye(4), first, volume)
        r = tracker.track(seq[1].depth_mm, seq[1].rgb, far, volume)
        states[retry] = r.state
        if retry:
            assert np.linalg.norm(r.T_world_cam[:3, 3] - truth[1][:3, 3]) < 0.02 * scale
    assert states == {False: LOST, True: TRACKED}
    # half the view hidden: tracked, but the keyframe stays the fuller frame
    tracker = make_tracker(TrackerConfig(method="frame"), seq.intrinsics, scale)
    tracker.accept(
        seq[0].depth_mm, seq[0].rgb, np.eye(4), tracker.track(seq[0].depth_mm, seq[0].rgb, np.eye(4), volume), volume
    )
    kept = tracker.keyframe
    half = seq[1].depth_mm.copy()
    half[:, : half.shape[1] // 2] = 0
    r = tracker.track(half, seq[1].rgb, truth[1], volume)
    assert r.state == TRACKED
    tracker.accept(half, seq[1].rgb, r.T_world_cam, r, volume)
    assert tracker.keyframe is kept
    r = tracker.track(seq[2].depth_mm, seq[2].rgb, truth[2], volume)
    tracker.accept(seq[2].depth_mm, seq[2].rgb, r.T_world_cam, r, volume)
    assert r.state == TRACKED and tracker.keyframe is not kept


def test_holes_on_true_depth_are_drawn_in_the_unseen_space(tmp_path):
    """Where every pixel carves free space (true depth), a hole's points are its unseen cells, in
    the pocket, nearer the phantom's unsurveyed wall than its footprint at the wall's outer radius;
    on network depth ``auto`` keeps the footprint."""
    from colde_core import tum
    from colde_core.phantom import PhantomConfig, simulate
    from fusion.config import resolve_unseen_area
    from fusion.evaluate import _hole_config, read_mesh, true_holes
    from fusion.run import reconstruct_sequence

    assert (
        resolve_unseen_area(gt_config(volume=replace(ReconConfig().volume, max_view_angle_deg=None))).holes.hole_points
        == "space"
    )
    assert resolve_unseen_area(ReconConfig()).holes.hole_points == "footprint"
    seq = tmp_path / "seq"
    simulate(PhantomConfig(seed=3, frames=90, width=160, height=128), seq, progress=False)
    gv, gtri = read_mesh(seq / "mesh.ply")
    _, poses = tum.read(seq / "poses.txt")
    gaps = {}
    for how in ("space", "footprint"):
        cfg = gt_config()
        cfg.volume.max_blocks = 8000
        cfg.holes.hole_points = how
        cfg.holes.interval_s = 1e9  # one mesh, at the end: the holes then do not depend on the mesher's pace
        out = tmp_path / how
        summary = reconstruct_sequence(open_sequence(seq), out, cfg, progress=False)
        assert summary["resolved"]["hole_points"] == how
        truth = true_holes(
            gv, gtri, np.load(seq / "surveyed.npy"), np.array(poses), _hole_config(out), open_sequence(seq)
        )
        holes = json.loads((out / "holes.json").read_text())["holes"]
        assert holes and truth is not None
        unseen = truth["centroids"]
        gaps[how] = np.mean(
            [np.linalg.norm(np.array(h["points"])[:, None] - unseen[None], axis=2).min(axis=1).mean() for h in holes]
        )
    assert gaps["space"] < gaps["footprint"]


@pytest.mark.parametrize(("revisit", "aligner"), [(False, "icp"), (True, "icp"), (True, "odometry")])
def test_a_revisit_is_placed_by_the_wall_seen_before_not_by_the_drift_since(phantom_seq, revisit, aligner):
    """Forward along the clip and back over half of it on exact depth, with the chain of frames
    knocked 0.06 x scale sideways at the turn (drift). Frame to frame, the way back keeps the
    offset; with revisits, frames back near an anchor left long ago are aligned to it and the
    offset goes (down to the anchors' own error, about 0.015 x scale on this clip). Every frame
    placed by an anchor becomes the keyframe, so that the frames after it carry its pose and scale
    on. Behind the odometry (which aligns twice as many points across) a revisit's ICP still takes
    ICP's own width."""
    from colde_core.geometry import invert_pose
    from fusion.config import TrackerConfig, VolumeConfig
    from fusion.tracking import TRACKED, TRACKING_WIDTH, make_tracker
    from fusion.volume import TSDFVolume

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    G0 = invert_pose(seq[0].T_world_cam)
    truth = {i: G0 @ seq[i].T_world_cam for i in range(len(seq))}
    cfg = TrackerConfig(
        method="frame", revisit=revisit, revisit_path_rel=0.5, revisit_every=1, anchor_spacing_rel=0.1, aligner=aligner
    )
    tracker = make_tracker(cfg, seq.intrinsics, scale)
    n = len(seq)
    order = list(range(n)) + list(range(n - 2, n // 2, -1))
    drift = np.eye(4)
    errors, first_revisit, rekeyed = [], None, 0
    for step, i in enumerate(order):
        if step == n:  # the turn: everything chained from here on is off by the drift
            drift[:3, 3] = [0.06 * scale, 0.0, 0.0]
            tracker.keyframe.T_world_cam = drift @ tracker.keyframe.T_world_cam
        guess = drift @ truth[i] if step else np.eye(4)
        r = tracker.track(seq[i].depth_mm, seq[i].rgb, guess, volume)
        assert r.state == TRACKED, (step, r.reason)
        tracker.accept(seq[i].depth_mm, seq[i].rgb, r.T_world_cam, r, volume)
        if r.reason.startswith("revisit"):
            assert r.anchored
            rekeyed += np.allclose(tracker.keyframe.T_world_cam, r.T_world_cam)  # the next frame aligns to it
            if first_revisit is None:  # the offset the chain had, and what is left of it
                first_revisit = (np.linalg.norm(drift[:3, 3]), np.linalg.norm(r.T_world_cam[:3, 3] - truth[i][:3, 3]))
            drift = r.T_world_cam @ invert_pose(truth[i])  # what the chain carries on from
        errors.append(float(np.linalg.norm(r.T_world_cam[:3, 3] - truth[i][:3, 3])))
    back = np.mean(errors[-5:])  # the last five frames of the way back
    if revisit:
        before, after = first_revisit
        assert after < 0.35 * before  # the anchor's placement, not the chain's
        assert tracker.revisits >= 5
        assert rekeyed == tracker.revisits  # every one, whatever the keyframe_every count was (2 here)
        assert len(tracker.anchors) < n / 2  # spaced out: not every keyframe
        assert back < 0.03 * scale
        step = max(1, tracker.small.width // TRACKING_WIDTH)
        aligned_to = [a for a in tracker.anchors if a.cloud is not None]
        assert aligned_to and all(len(a.cloud.points) <= 1.2 * len(a.key.points) / step**2 for a in aligned_to)
    else:
        assert tracker.revisits == 0
        assert back > 0.05 * scale


def test_a_guess_so_far_off_that_no_point_meets_the_keyframe_is_lost_not_an_error(phantom_seq):
    """Open3D's coloured ICP raises when no point lies within the correspondence radius (a live
    refiner that passed many frames over can guess that far): the frame is lost, the tracker goes on."""
    from fusion.config import TrackerConfig, VolumeConfig
    from fusion.tracking import LOST, TRACKED, make_tracker
    from fusion.volume import TSDFVolume

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    tracker = make_tracker(
        TrackerConfig(method="frame", retry_from_keyframe=False, revisit=False), seq.intrinsics, scale
    )
    tracker.accept(
        seq[0].depth_mm, seq[0].rgb, np.eye(4), tracker.track(seq[0].depth_mm, seq[0].rgb, np.eye(4), volume), volume
    )
    far = np.eye(4)
    far[:3, 3] = [0.0, 0.0, 20 * scale]  # twenty lumen depths away
    r = tracker.track(seq[1].depth_mm, seq[1].rgb, far, volume)
    assert r.state == LOST and r.overlap == 0.0 and "overlap" in r.reason
    r = tracker.track(seq[1].depth_mm, seq[1].rgb, np.eye(4), volume)
    assert r.state == TRACKED


def test_the_frame_trackers_odometry_pulls_a_wrong_guess_towards_the_true_motion(phantom_seq):
    """``aligner`` odometry (the default): Open3D's RGB-D odometry of this frame's image and depth
    against the keyframe's, from a guess 0.05 x scale and 1 degree off, lands within half that
    distance of the true motion (its depth Huber threshold holds it near the guess: at 0.05 x
    scale it converges on exact depth, which network depth does not reward); where its linear
    system is singular (a view with no texture and no shape) ICP stands in, and the failure is
    counted, not raised."""
    from colde_core.geometry import invert_pose
    from fusion.config import TrackerConfig, VolumeConfig
    from fusion.tracking import TRACKED, make_tracker, rotation_deg
    from fusion.volume import TSDFVolume

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    truth = invert_pose(seq[0].T_world_cam) @ seq[2].T_world_cam
    c, s = np.cos(np.radians(1)), np.sin(np.radians(1))
    guess = truth @ np.array(
        [[c, -s, 0, 0.033 * scale], [s, c, 0, -0.033 * scale], [0, 0, 1, 0.017 * scale], [0, 0, 0, 1]]
    )
    off = np.linalg.norm(guess[:3, 3] - truth[:3, 3])

    def aligned(huber_rel):
        cfg = TrackerConfig(
            method="frame", retry_from_keyframe=False, revisit=False, odometry_depth_huber_rel=huber_rel
        )
        tracker = make_tracker(cfg, seq.intrinsics, scale)
        tracker.accept(
            seq[0].depth_mm,
            seq[0].rgb,
            np.eye(4),
            tracker.track(seq[0].depth_mm, seq[0].rgb, np.eye(4), volume),
            volume,
        )
        r = tracker.track(seq[2].depth_mm, seq[2].rgb, guess, volume)
        assert r.state == TRACKED and r.refined and tracker.odometry_failures == 0
        return np.linalg.norm(r.T_world_cam[:3, 3] - truth[:3, 3]), rotation_deg(
            r.T_world_cam[:3, :3].T @ truth[:3, :3]
        )

    assert TrackerConfig().aligner == "odometry"
    moved, turned = aligned(TrackerConfig().odometry_depth_huber_rel)
    assert moved < 0.5 * off and turned < 1.5
    assert aligned(0.05)[0] < 0.15 * off  # a looser threshold converges on exact depth
    # a grey wall at one depth: nothing for the odometry to hold; ICP stands in, no exception
    flat, grey = np.full_like(seq[0].depth_mm, scale), np.full_like(seq[0].rgb, 128)
    tracker = make_tracker(
        TrackerConfig(method="frame", retry_from_keyframe=False, revisit=False), seq.intrinsics, scale
    )
    tracker.accept(flat, grey, np.eye(4), tracker.track(flat, grey, np.eye(4), volume), volume)
    tracker.track(flat, grey, np.eye(4), volume)
    assert tracker.odometry_failures == tracker.cfg.gain_passes  # each pass fell back
    # the same for the map ray-cast odometry (model_odometry), whose singular system (seen on val
    # colon 2000) raised out of colde-reconstruct before; Open3D's error stood in for here
    model_tracker = make_tracker(TrackerConfig(method="model_odometry"), seq.intrinsics, scale)
    model_map = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    model_map.integrate(seq[0].depth_mm, seq[0].rgb, seq.intrinsics.K, np.eye(4))

    def singular(*args):
        raise RuntimeError("[Open3D Error] DecodeAndSolve6x6: Singular 6x6 linear system detected, tracking failed.")

    model_tracker._odometry = singular
    r = model_tracker.track(seq[1].depth_mm, seq[1].rgb, np.eye(4), model_map)
    assert model_tracker.odometry_failures == 1 and r.state == TRACKED and r.refined  # ICP of the points stood in
    from fusion.config import config_from_dict

    with pytest.raises(ValueError, match="config.tracker.aligner: expected one of 'icp', 'odometry', got 'direct'"):
        config_from_dict({"tracker": {"aligner": "direct"}})
    with pytest.raises(
        ValueError,
        match="tracker.odometry_iterations must be a list of iteration counts of at least 1, got \\(10, 0\\)",
    ):
        config_from_dict({"tracker": {"odometry_iterations": [10, 0]}})


def test_the_depth_gain_reads_any_number_of_points():
    """``depth_gain`` samples the depth where another view's points land; cv2.remap takes maps of
    under 32767 rows, and every pixel of a 288 x 224 frame (the odometry's stride behind a border)
    is 64 512 points. A depth 1.25 times the points' reads a gain of 0.8, however many there are."""
    from fusion.tracking import depth_gain

    K = np.array([[100.0, 0, 143.5], [0, 100.0, 111.5], [0, 0, 1]])
    v, u = np.mgrid[0:224, 0:288].astype(np.float32)
    z = np.full(u.shape, 20.0, np.float32)
    points = np.stack([(u - 143.5) * z / 100, (v - 111.5) * z / 100, z], -1).reshape(-1, 3)
    assert len(points) > 32767
    assert depth_gain(points, np.eye(4), np.full(u.shape, 25.0, np.float32), K) == pytest.approx(0.8, rel=1e-4)
    assert depth_gain(points[:40], np.eye(4), np.full(u.shape, 25.0, np.float32), K) == 1.0  # too few: no reading


def test_a_light_whose_gain_swings_neither_moves_the_odometry_nor_fails_the_check(phantom_seq):
    """``odometry_gain`` (on): the frame tracker's odometry and photometric check compare images
    brought to the same median brightness, so a frame 30% brighter than the keyframe (flicker, an
    auto-gain) is aligned where the unchanged frame is and passes the check; off, the check fails it."""
    from colde_core.geometry import invert_pose
    from fusion.config import TrackerConfig, VolumeConfig
    from fusion.tracking import TRACKED, make_tracker
    from fusion.volume import TSDFVolume

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    scale = float(np.median(seq[0].depth_mm[seq[0].depth_mm > 0]))
    volume = TSDFVolume(VolumeConfig(max_blocks=2000), scale)
    truth = invert_pose(seq[0].T_world_cam) @ seq[1].T_world_cam
    brighter = np.clip(seq[1].rgb.astype(np.float32) * 1.3, 0, 255).astype(np.uint8)
    residual, poses = {}, {}
    for gain in (True, False):
        tracker = make_tracker(TrackerConfig(method="frame", odometry_gain=gain, revisit=False), seq.intrinsics, scale)
        tracker.accept(
            seq[0].depth_mm,
            seq[0].rgb,
            np.eye(4),
            tracker.track(seq[0].depth_mm, seq[0].rgb, np.eye(4), volume),
            volume,
        )
        for name, rgb in (("same", seq[1].rgb), ("brighter", brighter)):
            residual[gain, name] = tracker.photometric_residual(seq[1].depth_mm, rgb, seq[0].rgb, invert_pose(truth))
            r = tracker.track(seq[1].depth_mm, rgb, truth, volume)
            assert r.state == TRACKED or not gain
            poses[gain, name] = r.T_world_cam
    limit = TrackerConfig().max_photometric
    assert residual[False, "brighter"] > max(limit, 5 * residual[False, "same"])  # off: the check fails it
    assert residual[True, "brighter"] < min(0.5 * limit, 0.25 * residual[False, "brighter"])  # on: it passes
    assert np.abs(poses[True, "brighter"][:3, 3] - poses[True, "same"][:3, 3]).max() < 0.02 * scale


def test_the_user_settings_are_settings_and_the_reference_lists_exactly_them():
    """The dozen settings a user changes exist, the rest are the tuning group, and the reference
    page's settings table names exactly the user ones."""
    from pathlib import Path

    from fusion.config import USER_SETTINGS, setting_names, tuning_settings

    names = setting_names()
    assert len(names) == len(set(names)) > 50
    assert set(USER_SETTINGS) <= set(names) and 10 <= len(USER_SETTINGS) <= 16
    assert sorted(tuning_settings() + list(USER_SETTINGS)) == sorted(names)
    page = (Path(__file__).parents[2] / "docs" / "reconstruction.md").read_text()
    table = page[page.index("## Settings") :].split("\n\n")[2]
    listed = [line.split("`")[1] for line in table.splitlines()[2:]]
    assert listed == list(USER_SETTINGS)
