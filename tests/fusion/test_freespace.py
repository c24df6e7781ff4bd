"""The free-space grid and the frontier hole finder on a tube with a pocket behind a leaning fold."""

from dataclasses import replace

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest

from colde_core.geometry import backproject
from fusion.config import HoleConfig
from fusion.freespace import FREE, OCCUPIED, FreeSpace
from fusion.holes import HoleFinder

W, H, F = 96, 72, 33.6  # a 110-degree camera, small


def surface_of_revolution(profile: np.ndarray, segments: int = 180) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the profile (n, 2) of (s, r) turned about the tube's axis (world -z)."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    s, r = profile[:, 0], profile[:, 1]
    v = np.stack([r[:, None] * np.cos(a), r[:, None] * np.sin(a), -s[:, None] * np.ones_like(a)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(len(profile) - 1), np.arange(segments), indexing="ij")
    p, q = i * segments + j, i * segments + (j + 1) % segments
    tris = np.concatenate([np.stack([p, q, p + segments], -1), np.stack([q, q + segments, p + segments], -1)]).reshape(
        -1, 3
    )
    return v, tris


def tube_with_pocket(fold: bool):
    """A 20 mm tube 150 mm long; with ``fold``, a thin fold rises at s = 60 mm and leans forward
    to r = 12 mm at s = 70 mm, so the wall behind it (s 60..70) faces no camera looking down +s."""
    wall = surface_of_revolution(np.stack([np.linspace(0, 150, 151), np.full(151, 20.0)], 1))
    parts = [wall]
    if fold:
        parts.append(surface_of_revolution(np.stack([np.linspace(60, 70, 11), np.linspace(20, 12, 11)], 1)))
    scene = o3d.t.geometry.RaycastingScene()
    for v, t in parts:
        scene.add_triangles(o3c.Tensor(v.astype(np.float32)), o3c.Tensor(t.astype(np.uint32)))
    return scene


def poses_along(n=50, start=0.0, end=120.0):
    poses = np.repeat(np.eye(4)[None], n, 0)
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down world -z, image up = world +y
    poses[:, 2, 3] = -np.linspace(start, end, n)
    return poses


def render(scene, T):
    K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3c.Tensor(K), o3c.Tensor(np.linalg.inv(T)), W, H)
    t_hit = scene.cast_rays(rays)["t_hit"].numpy()
    dirs = rays.numpy()[..., 3:]
    z_axis = T[:3, 2]
    depth = np.where(np.isfinite(t_hit), t_hit * (dirs @ z_axis), 0).astype(np.float32)  # hit = origin + t dir
    return depth, K


def fused(fold: bool, cfg: HoleConfig):
    scene, poses = tube_with_pocket(fold), poses_along()
    space = FreeSpace(cfg.space_cell_rel * 20.0, max_range=60.0)
    walls = []
    for T in poses:
        depth, K = render(scene, T)
        space.carve(T, depth, K)
        P = backproject(depth, K)[depth > 0]
        walls.append(P @ T[:3, :3].T + T[:3, 3])
    wall = np.concatenate(walls)[::3]
    space.mark_occupied(wall)
    return space, wall, poses


def test_carving_marks_the_lumen_free_and_the_wall_occupied():
    space, _, _ = fused(False, HoleConfig())
    assert space.views == 50

    def cell(p):
        return tuple(np.floor(np.array(p) / space.cell).astype(np.int64) - space.lo)

    centre, on_wall, behind = cell([0.0, 0.0, -80.5]), cell([19.9, 0.1, -80.5]), cell([22.5, 0.1, -80.5])
    assert space.grid[centre] == FREE
    assert space.grid[on_wall] & OCCUPIED
    assert space.grid[behind] == 0


def test_the_pocket_behind_a_leaning_fold_is_found_in_3d():
    cfg = HoleConfig()
    space, wall, poses = fused(True, cfg)
    frames = np.arange(len(poses))
    frontier = HoleFinder(cfg, scale=20.0).find(wall, 2 * np.pi * 20 * 150, poses, frames, space)
    near = [h for h in frontier.holes if 55 <= h.distance <= 80]
    assert near and len(near) == len(frontier.holes), [
        (h.distance, h.area) for h in frontier.holes
    ]  # nothing else along the seen tube
    for hole in near:
        assert np.hypot(*hole.center[:2]) > 12.0  # out toward the wall, behind the fold's tip
    assert sum(h.area for h in near) > 40.0
    assert frontier.coverage["fraction"] < 0.99


def test_a_seen_tube_has_no_frontier_holes():
    cfg = HoleConfig()
    space, wall, poses = fused(False, cfg)
    report = HoleFinder(cfg, scale=20.0).find(wall, 2 * np.pi * 20 * 150, poses, np.arange(len(poses)), space)
    assert report.holes == []
    assert report.coverage["fraction"] == pytest.approx(1.0)


def test_the_grid_grows_and_keeps_what_it_held():
    space = FreeSpace(2.0, 40.0)
    depth = np.full((H, W), 30.0, np.float32)
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    T = np.eye(4)
    space.carve(T, depth, K)
    before = int((space.grid == FREE).sum())
    T2 = np.eye(4)
    T2[2, 3] = 200.0
    space.carve(T2, depth, K)
    assert int((space.grid == FREE).sum()) == pytest.approx(2 * before, rel=0.02)


def test_a_withdrawal_that_turns_back_is_travelled_once():
    from fusion.holes import travelled

    s = np.concatenate(
        [np.linspace(0, 60, 61), np.linspace(59, 30, 30), np.linspace(31, 100, 70)]
    )  # on, back 30 mm, on
    positions = np.stack([np.zeros_like(s), np.zeros_like(s), -s], 1)
    kept = travelled(positions)
    assert np.all(np.diff(-positions[kept, 2]) > 0)  # monotone along the colon
    assert -positions[kept[0], 2] == 0 and -positions[kept[-1], 2] == 100
    assert len(kept) == 101  # 0..60 once, then 61..100 on the way on


def test_the_shadow_redone_where_it_changed_equals_the_whole_grid_redone():
    """Reads between carvings recompute only the changed box; the answer is the full one."""
    cfg = HoleConfig()
    scene, poses = tube_with_pocket(True), poses_along()
    steps = 5
    inc = FreeSpace(cfg.space_cell_rel * 20.0, max_range=60.0)
    for k, T in enumerate(poses):
        depth, K = render(scene, T)
        inc.carve(T, depth, K)
        if k % 7 == 6:
            inc.shadow(steps)  # read now and then, as the mesher does
    got = inc.shadow(steps)
    full = FreeSpace(inc.cell, 60.0)
    full.grid, full.lo = inc.grid.copy(), inc.lo.copy()
    want = full.shadow(steps)
    assert len(want) > 50
    assert set(map(tuple, np.round(got / inc.cell).astype(int))) == set(
        map(tuple, np.round(want / inc.cell).astype(int))
    )


def test_free_faces_count_the_frontier_surface_of_a_cell():
    space = FreeSpace(1.0, 40.0)
    space._fit(np.zeros(3, np.int64), np.full(3, 4, np.int64))
    space._set(np.array([[2, 2, 1], [2, 1, 2], [1, 1, 1]]), FREE)  # two face neighbours of (2, 2, 2), one diagonal
    counts = space.free_faces(np.array([[2.5, 2.5, 2.5], [3.5, 3.5, 3.5], [2.5, 2.5, 1.5]]))
    assert counts.tolist() == [2, 0, 0]


def test_coverage_counts_the_frontier_surface_as_unseen_wall():
    cfg = HoleConfig(unseen_area="frontier")
    space, wall, poses = fused(True, cfg)
    report = HoleFinder(cfg, scale=20.0).find(wall, 2 * np.pi * 20 * 150, poses, np.arange(len(poses)), space)
    cov = report.coverage
    assert cov["unseen_area"] > 40.0  # the pocket behind the fold: its opening is more than 40 mm^2
    assert cov["fraction"] == pytest.approx(cov["seen_area"] / (cov["seen_area"] + cov["unseen_area"]))
    footprint = HoleFinder(replace(cfg, unseen_area="footprint"), scale=20.0).find(
        wall, 2 * np.pi * 20 * 150, poses, np.arange(len(poses)), space
    )
    assert footprint.coverage["seen_area"] == pytest.approx(cov["seen_area"])
    # hidden: the wall behind the fold (2 pi 20 x 10 mm) and the fold's underside (a cone, about
    # 2 pi 16 x 12.8 mm), 2540 mm^2; the footprint counts the wall under the pocket only
    hidden = 2 * np.pi * 20 * 10 + 2 * np.pi * 16 * np.hypot(10, 8)
    assert footprint.coverage["unseen_area"] < cov["unseen_area"] < hidden


def test_the_unseen_area_is_the_frontier_only_where_every_pixel_carves():
    from fusion.config import ReconConfig, VolumeConfig, resolve_unseen_area

    assert (
        resolve_unseen_area(ReconConfig(volume=VolumeConfig(max_view_angle_deg=None))).holes.unseen_area == "frontier"
    )
    assert resolve_unseen_area(ReconConfig()).holes.unseen_area == "footprint"  # network depth: only fused pixels carve
    kept = ReconConfig(holes=HoleConfig(unseen_area="frontier"))
    assert resolve_unseen_area(kept).holes.unseen_area == "frontier"


def test_wall_looked_at_too_obliquely_to_fuse_counts_as_seen_not_unseen():
    """A patch of the tube's wall reaches the views only negated (seen, too oblique to fuse): it
    carves nothing and is not in the map, so the footprint counts it unseen unless ``looked``."""
    cfg = HoleConfig(unseen_area="footprint")
    scene, poses = tube_with_pocket(False), poses_along()
    space = FreeSpace(cfg.space_cell_rel * 20.0, max_range=60.0)
    walls = []
    for T in poses:
        depth, K = render(scene, T)
        P = backproject(depth, K) @ T[:3, :3].T + T[:3, 3]
        a, s = np.arctan2(P[..., 1], P[..., 0]), -P[..., 2]
        patch = (depth > 0) & (a > 0) & (a < np.pi / 3) & (s > 60) & (s < 90)
        space.carve(T, np.where(patch, -depth, depth), K)
        walls.append(P[(depth > 0) & ~patch])
    wall = np.concatenate(walls)[::3]
    space.mark_occupied(wall)
    assert len(space.looked()) > 50
    cell = lambda p: tuple(np.floor(np.array(p) / space.cell).astype(np.int64) - space.lo)
    assert not space.grid[cell([17.3, 10.0, -75.0])] & OCCUPIED  # the patch's wall: no ray ended in it
    area = 2 * np.pi * 20 * 150 - 20 * np.pi / 3 * 30
    run = lambda looked: (
        HoleFinder(replace(cfg, looked=looked), scale=20.0)
        .find(wall, area, poses, np.arange(len(poses)), space)
        .coverage
    )
    off, on = run("off"), run("wall")
    assert off["fraction"] < 0.97  # the patch (about 6% of the judged wall) read as unseen
    assert on["fraction"] > 0.985
    assert on["seen_area"] + on["unseen_area"] == pytest.approx(off["seen_area"] + off["unseen_area"])


def _plane_view(depth_of_column, fill: int):
    """A 9 x 12 view of wall at a depth per image column, rays 15 cells apart where it lies at
    60 (f = 4 px)."""
    h, w, f = 9, 12, 4.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    depth = np.tile(np.asarray(depth_of_column, np.float32), (h, 1))
    space = FreeSpace(1.0, 100.0, fill=fill)
    space.carve(np.eye(4), depth, K)
    return space, K


def _state_at(space, K, u, v, z):
    p = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    return space.grid[tuple(np.floor(p / space.cell).astype(np.int64) - space.lo)]


def test_the_beams_between_decimated_rays_are_carved():
    """Decimated rays far apart leave unknown cells between them in open lumen (a frontier that
    reads as unseen wall); with ``fill`` the beams between them are free too."""
    between = [(u + 0.5, v + 0.5) for u in range(2, 9) for v in range(2, 6)]  # the middle of each square of four rays
    for fill, want in ((0, 0), (1, len(between))):
        space, K = _plane_view(np.full(12, 60.0), fill)
        free = sum(_state_at(space, K, u, v, 40.0) == FREE for u, v in between)
        assert free == want, (fill, free)


def test_the_beams_stop_at_the_nearest_of_their_four_rays():
    """Beside a fold's edge (near wall in the left columns, far wall in the right), the beam
    between them carves no deeper than the near wall: the pocket behind the edge stays unknown."""
    space, K = _plane_view(np.where(np.arange(12) < 6, 20.0, 60.0), 1)
    assert _state_at(space, K, 5.5, 4.5, 10.0) == FREE  # in front of the near wall
    assert _state_at(space, K, 5.5, 4.5, 40.0) == 0  # behind it, between the two rays: not carved
    assert _state_at(space, K, 7.5, 4.5, 40.0) == FREE  # between two far rays


def test_the_beams_are_carved_a_share_a_view_in_turn():
    """With ``fill`` 4 each view carves a quarter of the beams' sub-rays; four views of the same
    wall carve what one view carves with all of them."""
    h, w, f = 9, 12, 4.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    depth = np.full((h, w), 60.0, np.float32)
    whole, turns = FreeSpace(1.0, 100.0, fill=1), FreeSpace(1.0, 100.0, fill=4)
    whole.carve(np.eye(4), depth, K)
    turns.carve(np.eye(4), depth, K)
    once = int((turns.grid == FREE).sum())
    for _ in range(3):
        turns.carve(np.eye(4), depth, K)
    assert once < 0.8 * int((whole.grid == FREE).sum())
    assert np.array_equal(turns.grid == FREE, whole.grid == FREE)


def test_a_bad_ray_fill_is_refused_with_its_name():
    from fusion.config import config_from_dict

    for bad in (-1, 1.5, "4", True):
        with pytest.raises(ValueError, match="holes.ray_fill"):
            config_from_dict({"holes": {"ray_fill": bad}})
    assert config_from_dict({"holes": {"ray_fill": 0}}).holes.ray_fill == 0
