"""TSDF fusion on synthetic depth: surface position, the view-angle limit, block budget, hand-over to a mirror."""

import numpy as np
import pytest

from colde_core.geometry import camera_rays
from colde_core.types import Intrinsics
from fusion.config import VolumeConfig
from fusion.volume import BlockMirror, TSDFVolume, _facing

CAM = Intrinsics.from_fov(96, 80, 90.0)


def plane(z=20.0):
    return np.full((CAM.height, CAM.width), z, np.float32)


def rgb():
    return np.full((CAM.height, CAM.width, 3), 128, np.uint8)


def test_fused_plane_is_where_the_depth_says():
    vol = TSDFVolume(VolumeConfig(), scale=20.0)
    for _ in range(3):
        vol.integrate(plane(), rgb(), CAM.K, np.eye(4))
    keys, values = vol.take_touched()
    mirror = BlockMirror(vol.cfg, 20.0)
    mirror.update(keys, values)
    v, t, c = mirror.mesh()
    assert len(t) > 100
    assert np.median(np.abs(v[:, 2] - 20.0)) < 0.1 * vol.voxel + 0.05
    assert c.shape == v.shape and np.allclose(np.median(c, 0), 128 / 255, atol=0.02)


def test_render_sees_the_plane_in_world_coordinates():
    vol = TSDFVolume(VolumeConfig(), scale=20.0)
    T = np.eye(4)
    T[:3, 3] = [5.0, -3.0, 100.0]
    for _ in range(3):
        vol.integrate(plane(), rgb(), CAM.K, T)
    blocks = vol.frustum_blocks(plane(), CAM.K, T)
    view = vol.render(CAM.K, CAM.width, CAM.height, T, blocks)
    hit = view.depth > 0
    assert hit.mean() > 0.8
    assert np.median(view.depth[hit]) == pytest.approx(20.0, abs=0.3)
    assert np.median(view.points_world[hit][:, 2]) == pytest.approx(120.0, abs=0.3)
    assert np.median(np.abs(view.normals_world[hit][:, 2])) == pytest.approx(1.0, abs=0.02)


def test_block_budget_stops_growth_but_keeps_the_map():
    cfg = VolumeConfig(max_blocks=150)
    vol = TSDFVolume(cfg, scale=20.0)
    vol.integrate(plane(), rgb(), CAM.K, np.eye(4))
    first = vol.blocks
    T = np.eye(4)
    for x in np.linspace(10, 200, 8):
        T[0, 3] = x
        vol.integrate(plane(), rgb(), CAM.K, T)
    assert vol.full
    assert first <= vol.blocks <= 150


def test_touched_blocks_are_handed_over_once():
    vol = TSDFVolume(VolumeConfig(), scale=20.0)
    vol.integrate(plane(), rgb(), CAM.K, np.eye(4))
    keys, values = vol.take_touched()
    assert len(keys) == vol.blocks and len(values) == 3
    again, _ = vol.take_touched()
    assert len(again) == 0
    all_keys, _ = vol.all_blocks()
    assert len(all_keys) == vol.blocks


def _area(v, t):
    return float(0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum())


def test_the_mirror_re_meshes_only_what_changed_and_matches_a_full_extraction():
    from colde_core.geometry import make_pose as pose_from_rt
    from fusion.volume import _extract

    vol = TSDFVolume(VolumeConfig(), scale=20.0)
    mirror = BlockMirror(vol.cfg, 20.0)
    wall = plane(20.0) + np.linspace(0, 4, CAM.width, dtype=np.float32)[None]  # a slanted wall
    for step in range(10):  # the camera slides sideways: each hand-over is a new strip plus an overlap
        T = pose_from_rt(np.eye(3), np.array([10.0 * step, 0.0, 0.0]))
        for _ in range(3):
            vol.integrate(wall, rgb(), CAM.K, T)
        keys, values = vol.take_touched()
        mirror.update(keys, values)
        v, t, c = mirror.mesh()
        v_full, t_full, _ = _extract(vol.grid, vol.cfg.weight_threshold)
        assert len(t) == len(t_full) and len(t) > 500
        assert abs(_area(v, t) - _area(v_full, t_full)) < 1e-3 * _area(v_full, t_full)
        assert len(v) == len(c) and t.max() < len(v)
    assert len(mirror._parts) > 4
    assert mirror.extractions["full"] >= 1 and mirror.extractions["partial"] >= 1  # both paths ran
    # an update that touches one corner of the map leaves the other chunks' meshes as they were
    far = max(mirror._parts, key=lambda k: k[0])
    kept = mirror._parts[far][0]
    near = min(mirror._parts, key=lambda k: k[0])
    keys, values = vol.all_blocks()
    pick = np.all(np.floor_divide(keys, mirror.chunk) == near, axis=1)
    mirror.update(keys[pick], [x[pick] for x in values])
    mirror.mesh()
    assert mirror._parts[far][0] is kept


def test_a_hand_over_takes_at_most_its_limit_and_keeps_the_rest():
    vol = TSDFVolume(VolumeConfig(), scale=20.0)
    for _ in range(2):
        vol.integrate(plane(), rgb(), CAM.K, np.eye(4))
    everything = len(vol.all_blocks()[0])
    assert everything > 10
    first, _ = vol.take_touched(limit=7)
    second, values = vol.take_touched()
    assert len(first) == 7 and len(second) == everything - 7 and len(values[0]) == len(second)
    assert not set(map(tuple, first.tolist())) & set(map(tuple, second.tolist()))
    assert len(vol.take_touched()[0]) == 0


def tilted_plane(deg: float, z0: float = 20.0) -> np.ndarray:
    """z-depth of the plane through (0, 0, z0) whose normal is tilted ``deg`` about the y axis."""
    n = np.array([np.sin(np.radians(deg)), 0.0, -np.cos(np.radians(deg))])
    rays = camera_rays(CAM.K, CAM.width, CAM.height)
    t = (n @ [0.0, 0.0, z0]) / (rays @ n)
    return (rays[..., 2] * t).astype(np.float32)


@pytest.mark.parametrize("deg", [0.0, 30.0, 60.0])
def test_facing_reads_the_angle_between_view_ray_and_surface(deg):
    cos = _facing(tilted_plane(deg), CAM.K, 2)
    centre = cos[CAM.height // 2, CAM.width // 2]
    assert centre == pytest.approx(np.cos(np.radians(deg)), abs=0.01)
    assert cos.shape == (CAM.height, CAM.width) and np.isfinite(cos).all()
    assert _facing(tilted_plane(deg)[:9, :9], CAM.K, 8).shape == (9, 9)  # a tiny frame: the spacing shrinks to fit
    assert (_facing(np.full((2, 2), 20.0, np.float32), CAM.K, 8) == 1).all()  # too small for any slope: kept


def test_oblique_depth_is_not_integrated_when_a_view_angle_limit_is_set():
    depth = tilted_plane(40.0)  # the 90-degree view meets it at 0-85 degrees across the image
    n = np.array([np.sin(np.radians(40.0)), 0.0, -np.cos(np.radians(40.0))])
    rays = camera_rays(CAM.K, CAM.width, CAM.height)
    true_deg = np.degrees(np.arccos(np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)))
    in_range = depth <= 2.5 * 20.0  # VolumeConfig.depth_max_rel x scale
    for limit in (30.0, 60.0):
        keep = TSDFVolume(VolumeConfig(max_view_angle_deg=limit, slope_px=2), scale=20.0).integrable(depth, CAM.K)
        assert 0.1 < keep.mean() < 0.9
        assert (keep == (in_range & (true_deg <= limit))).mean() > 0.98
    assert (TSDFVolume(VolumeConfig(max_view_angle_deg=None), scale=20.0).integrable(depth, CAM.K) == in_range).all()


def test_the_far_limit_is_in_mm_when_the_map_is_metric():
    """A first frame that looks at a near fold (scale 15) must not cut the map at 2.5 x 15 mm when
    the map is in mm: the limit is then ``depth_max_mm``."""
    far = plane(45.0)
    relative = TSDFVolume(VolumeConfig(max_view_angle_deg=None), scale=15.0)
    metric = TSDFVolume(VolumeConfig(max_view_angle_deg=None), scale=15.0, mm_per_unit=1.0)
    assert relative.depth_max == pytest.approx(37.5) and metric.depth_max == pytest.approx(50.0)
    assert not relative.integrable(far, CAM.K).any()
    assert metric.integrable(far, CAM.K).all()
    in_units = TSDFVolume(VolumeConfig(), scale=15.0, mm_per_unit=2.0)  # 2 mm a unit: 25 units
    assert in_units.depth_max == pytest.approx(25.0)
    assert TSDFVolume(VolumeConfig(depth_max_mm=None), scale=15.0, mm_per_unit=1.0).depth_max == pytest.approx(37.5)


def test_the_mirror_keeps_its_area_and_new_samples_per_chunk():
    vol = TSDFVolume(VolumeConfig(), scale=20.0)
    for _ in range(3):
        vol.integrate(plane(), rgb(), CAM.K, np.eye(4))
    mirror = BlockMirror(vol.cfg, 20.0, sample_spacing=0.5, capacity=64)
    mirror.update(*vol.take_touched())
    v, t, _ = mirror.mesh()
    a, b, c = (v[t[:, k]].astype(np.float64) for k in range(3))
    assert mirror.area() == pytest.approx(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum(), rel=1e-6)
    fresh = mirror.fresh_samples()
    assert len(fresh) == len(mirror.samples()) > 0
    assert len(mirror.fresh_samples()) == 0  # nothing extracted since
    vol.integrate(plane(), rgb(), CAM.K, np.eye(4))
    mirror.update(*vol.take_touched())
    assert len(mirror.fresh_samples()) > 0


def test_assemble_joins_parts_with_their_vertex_offsets():
    from fusion.volume import assemble

    rng = np.random.default_rng(1)
    parts = []
    for n in (5, 3, 7):
        v = rng.normal(size=(n, 3)).astype(np.float32)
        parts.append((v, rng.integers(0, n, size=(2 * n, 3)).astype(np.int32), rng.random((n, 3)).astype(np.float32)))
    v, t, c = assemble(parts)
    assert t.dtype == np.int32 and len(v) == 15 and len(t) == 30
    for k, (pv, pt, pc) in enumerate(parts):
        o = sum(len(p[0]) for p in parts[:k])
        start = sum(len(p[1]) for p in parts[:k])
        assert np.array_equal(v[t[start : start + len(pt)]], pv[pt])
        assert np.array_equal(c[o : o + len(pv)], pc)
    empty = assemble([])
    assert [len(a) for a in empty] == [0, 0, 0]
