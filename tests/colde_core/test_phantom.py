"""The phantom's ground truth agrees with itself and with the contract (docs/api.md section 1)."""

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from colde_core.geometry import backproject, camera_rays, transform_points
from colde_core.phantom import PhantomConfig
from colde_core.phantom.colon import ColonConfig, build_colon, face_normals
from colde_core.phantom.simulate import build_phantom
from colde_core.readers import ColdeSequence


@pytest.fixture(scope="module")
def seq(phantom_seq):
    return ColdeSequence(phantom_seq[0])


@pytest.fixture(scope="module")
def gt_mesh(phantom_seq):
    mesh = trimesh.load(phantom_seq[0] / "mesh.ply", process=False)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    return mesh, scene


def test_folder_is_contract_exact(phantom_seq):
    root, cfg, _ = phantom_seq
    meta = json.loads((root / "camera.json").read_text())
    assert meta["format"] == "colde-seq" and meta["version"] == 1
    assert (meta["width"], meta["height"]) == (cfg.width, cfg.height)
    assert np.array(meta["K"]).shape == (3, 3) and meta["distortion"] is None and meta["fps"] == cfg.fps
    assert meta["survey_max_depth_mm"] == cfg.survey_max_depth_mm
    for sub, dtype, channels in (("rgb", np.uint8, 3), ("depth", np.uint16, 1), ("normals", np.uint16, 3)):
        names = sorted(p.name for p in (root / sub).iterdir())
        assert names == [f"{i:06d}.png" for i in range(cfg.frames)]
        img = cv2.imread(str(root / sub / names[0]), cv2.IMREAD_UNCHANGED)
        assert img.dtype == dtype and img.shape[:2] == (cfg.height, cfg.width)
        assert (1 if img.ndim == 2 else img.shape[2]) == channels
    lines = (root / "poses.txt").read_text().splitlines()
    assert len(lines) == cfg.frames and [int(line.split()[0]) for line in lines] == list(range(cfg.frames))
    assert all(len(line.split()) == 8 for line in lines)
    mesh = trimesh.load(root / "mesh.ply", process=False)
    surveyed = np.load(root / "surveyed.npy")
    assert surveyed.dtype == bool and surveyed.shape == (len(mesh.faces),)
    assert 0.01 < surveyed.mean() < 0.9


def test_depth_back_projects_onto_the_mesh(seq, gt_mesh):
    _, scene = gt_mesh
    dists = []
    for i in (0, 10, 29):
        f = seq[i]
        valid = f.depth_mm > 0
        assert valid.mean() > 0.8
        pts = transform_points(f.T_world_cam, backproject(f.depth_mm, seq.intrinsics.K)[valid])
        dists.append(scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy())
    d = np.concatenate(dists)
    assert np.median(d) < 0.005, np.median(d)  # well under 0.02 mm
    assert np.percentile(d, 99) < 0.05


def test_normals_agree_with_the_mesh(seq, gt_mesh):
    mesh, scene = gt_mesh
    fn = face_normals(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    f = seq[15]
    valid = f.depth_mm > 0
    pts = transform_points(f.T_world_cam, backproject(f.depth_mm, seq.intrinsics.K)[valid])
    closest = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
    n_world = fn[closest["primitive_ids"].numpy().astype(np.int64)]
    n_cam = n_world @ f.T_world_cam[:3, :3]
    cos = np.sum(n_cam * f.normals[valid], axis=1) / np.linalg.norm(f.normals[valid], axis=1)
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert np.median(angle) < 1.0, np.median(angle)
    assert np.percentile(angle, 95) < 5.0
    # normals face the camera: the lumen wall is seen from inside
    rays = camera_rays(seq.intrinsics.K, seq.intrinsics.width, seq.intrinsics.height)[valid]
    assert np.mean(np.sum(f.normals[valid] * rays, axis=1) < 0) > 0.99


def test_surveyed_marks_exactly_what_rays_hit(phantom_seq, seq, gt_mesh):
    _, scene = gt_mesh
    surveyed = np.load(phantom_seq[0] / "surveyed.npy")
    max_depth = seq.survey_max_depth_mm
    K, w, h = seq.intrinsics.K, seq.intrinsics.width, seq.intrinsics.height
    hit_any = np.zeros_like(surveyed)
    for f in seq:
        dirs = camera_rays(K, w, h).reshape(-1, 3) @ f.T_world_cam[:3, :3].T
        rays = np.concatenate([np.broadcast_to(f.T_world_cam[:3, 3], dirs.shape), dirs], axis=1)
        ans = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t, ids = ans["t_hit"].numpy(), ans["primitive_ids"].numpy().astype(np.int64)
        hit_any[ids[np.isfinite(t) & (t < max_depth)]] = True
    agree = np.mean(hit_any == surveyed)
    assert agree > 0.999, agree
    assert np.mean(surveyed[hit_any]) > 0.99


def test_folds_hide_wall_inside_the_travelled_segment(phantom_seq, seq):
    """Some wall between the first and last camera position, within survey range, is never seen."""
    surveyed = np.load(phantom_seq[0] / "surveyed.npy")
    mesh = trimesh.load(phantom_seq[0] / "mesh.ply", process=False)
    centres = mesh.triangles_center
    path = np.array([f.T_world_cam[:3, 3] for f in seq])
    # wall near the travelled path: within 30 mm of some camera centre
    near = np.min(np.linalg.norm(centres[:, None, :] - path[None, ::5, :], axis=2), axis=1) < 30.0
    assert near.sum() > 1000
    unseen = 1.0 - surveyed[near].mean()
    assert 0.01 < unseen < 0.8, unseen


def test_same_seed_same_clip_other_seed_other_colon(phantom_seq, seq):
    _, cfg, _ = phantom_seq
    phantom = build_phantom(PhantomConfig(seed=cfg.seed, frames=cfg.frames, width=cfg.width, height=cfg.height))
    frame, _ = phantom.render_frame(0)
    assert np.array_equal(frame.rgb, seq[0].rgb)
    assert np.allclose(frame.T_world_cam, seq[0].T_world_cam, atol=1e-5)
    a = build_colon(ColonConfig(length_mm=100), seed=1)
    b = build_colon(ColonConfig(length_mm=100), seed=2)
    assert np.abs(a.vertices - b.vertices).mean() > 1.0


def test_colon_shape_is_colon_like():
    cfg = ColonConfig(length_mm=300)
    for seed in range(3):
        colon = build_colon(cfg, seed)
        assert 40.0 <= 2 * colon.mean_radius_mm <= 60.0
        S = colon.segments_around
        r = np.linalg.norm(colon.vertices.reshape(colon.rings, S, 3) - colon.centreline[:, None], axis=2)
        per_ring = r.max(axis=1)
        # haustral folds: the lumen narrows by over 20% at folds, every 16 to 28 mm
        fold_rings = r.min(axis=1) < 0.75 * np.median(per_ring)
        assert 0.02 < fold_rings.mean() < 0.5
        # three lobes: the radius around a fold-free ring has three maxima
        ring = r[np.argmax(r.min(axis=1))]
        spectrum = np.abs(np.fft.rfft(ring - ring.mean()))
        assert np.argmax(spectrum[1:8]) + 1 == 3
        # inward-facing triangles
        normals = face_normals(colon.vertices, colon.triangles)
        radial = colon.vertices[colon.triangles[:, 0]] - colon.centreline[colon.triangles[:, 0] // S]
        assert np.mean(np.sum(normals * radial, axis=1) < 0) > 0.99


def test_camera_path_is_a_withdrawal_inside_the_lumen(phantom_seq, seq):
    _, cfg, _ = phantom_seq
    path = np.array([f.T_world_cam[:3, 3] for f in seq])
    step = np.linalg.norm(np.diff(path, axis=0), axis=1) * cfg.fps  # mm/s
    assert 1.0 < np.median(step) < 20.0
    for f in seq:
        assert f.depth_mm[f.depth_mm > 0].min() > 1.0  # never inside the wall


def test_options_motion_blur_and_flicker_change_the_image_not_the_truth():
    base = PhantomConfig(seed=1, frames=4, width=96, height=80)
    plain = build_phantom(base)
    blur_cfg = PhantomConfig(seed=1, frames=4, width=96, height=80)
    blur_cfg.appearance.motion_blur = 4
    blur_cfg.appearance.flicker = 0.3
    blurred = build_phantom(blur_cfg)
    a, _ = plain.render_frame(2)
    b, _ = blurred.render_frame(2)
    assert np.array_equal(a.depth_mm, b.depth_mm)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() > 1.0
