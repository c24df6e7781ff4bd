"""Hole finding on a synthetic tube with known missing patches."""

import numpy as np
import pytest

from fusion.config import HoleConfig
from fusion.holes import (
    SEEN,
    UNSEEN,
    Centreline,
    HoleFinder,
    KeptClusters,
    UnrollCache,
    cell_keys,
    close_wrapped,
    wrapped_components,
)


def straight_path(n=60, length=120.0):
    """Camera looking down +z along the tube axis, image up = -y_cam = +y_world."""
    poses = np.repeat(np.eye(4)[None], n, 0)
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0]) @ np.eye(3)  # x right, y down (world -y), z forward (world -z)
    poses[:, 2, 3] = -np.linspace(0, length, n)
    return poses


def tube_points(radius=20.0, length=120.0, missing=()):
    """Dense wall points of a straight tube along -z; ``missing`` = (s0, s1, deg0, deg1) patches removed."""
    s = np.arange(0, length, 0.4)
    a = np.radians(np.arange(0, 360, 1.0))
    S, A = np.meshgrid(s, a, indexing="ij")
    keep = np.ones_like(S, bool)
    deg = np.degrees(A)
    for s0, s1, d0, d1 in missing:
        keep &= ~((S >= s0) & (S <= s1) & (deg >= d0) & (deg <= d1))
    x, y = radius * np.cos(A), radius * np.sin(A)
    return np.stack([x[keep], y[keep], -S[keep]], 1)


def test_centreline_unrolls_distance_and_angle():
    poses = straight_path()
    line = Centreline(poses[:, :3, 3], -poses[:, :3, 1], step=1.0, smooth=10.0)
    pts = np.array([[20.0, 0, -50.0], [0, 20.0, -30.0]])
    s, theta, r, _ = line.unroll(pts)
    assert s == pytest.approx([50.0, 30.0], abs=0.6)
    assert r == pytest.approx([20.0, 20.0], abs=1e-6)
    # the reference "up" is the first camera's up (+y world): the point at +y has angle 0
    assert np.degrees(theta[1]) % 360 == pytest.approx(0.0, abs=1e-6)
    assert abs(np.degrees(theta[0]) - 90.0) % 180 == pytest.approx(0.0, abs=1e-6)


def test_kept_unrolls_are_the_fresh_ones_as_the_path_grows_and_bends():
    """A growing, bending path: every update's kept answers equal a fresh unroll, and most of
    the wall far behind the camera is answered from what was kept."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 3 * np.pi, 400)
    path = np.stack([60 * np.sin(t / 2), 25 * np.sin(t), -40 * t], 1)  # a bend in two planes
    ups = np.tile([0.0, 1.0, 0.0], (len(path), 1))
    near = rng.integers(0, len(path), 6000)  # the wall beside the path, as far as the camera went
    wall = path[near] + rng.normal(0, 15, (6000, 3))
    keys = np.arange(len(wall), dtype=np.int64)
    cache = UnrollCache()
    reused = []
    for n in range(40, len(path) + 1, 30):
        line = Centreline(path[:n], ups[:n], step=1.0, smooth=10.0)
        cache.rebase(line)
        shown = np.flatnonzero((near < n) & (rng.random(len(wall)) < 0.9))  # some points come and go
        kept = cache.unroll("wall", keys[shown], wall[shown])
        fresh = line.unroll(wall[shown])
        for a, b in zip(kept, fresh):
            np.testing.assert_array_equal(a, b)
        reused.append(cache.reused / len(shown))
    assert cache.stable > 0.9 * len(line.s)
    assert np.mean(reused[3:]) > 0.6  # the wall behind is kept


def test_kept_clusters_are_dbscans_as_cells_come_and_go():
    """Cells added and removed update after update (clusters growing, merging, splitting): the kept
    labels equal DBSCAN's on the whole set, numbered alike, and far clusters are not redone."""
    import open3d as o3d

    rng = np.random.default_rng(5)
    cell = 0.5
    blobs = [rng.integers(0, 60, 3) + rng.integers(-3, 4, (80, 3)) for _ in range(25)]
    cells = np.unique(np.concatenate(blobs), axis=0)
    kept = KeptClusters(1.8, cell)
    redone = []
    for step in range(8):
        if step:
            gone = rng.random(len(cells)) < 0.01  # a few cells seen at last (splits)
            grow = cells[rng.integers(0, len(cells), 30)] + rng.integers(-2, 3, (30, 3))  # merges
            cells = np.unique(np.concatenate([cells[~gone], grow]), axis=0)
        cells = cells[rng.permutation(len(cells))]
        pts = (cells + 0.5) * cell
        labels = kept.labels(cell_keys(cells), pts)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        np.testing.assert_array_equal(labels, np.asarray(cloud.cluster_dbscan(eps=1.8 * cell, min_points=1)))
        redone.append(kept.reclustered / len(cells))
    assert labels.max() > 5
    assert redone[0] == 1.0 and np.mean(redone[1:]) < 0.9


def test_wrapped_components_join_across_the_seam():
    m = np.zeros((5, 12), bool)
    m[2, 0] = m[2, 11] = True
    m[0, 5] = True
    labels = wrapped_components(m)
    assert labels[2, 0] == labels[2, 11] != 0
    assert labels[0, 5] not in (0, labels[2, 0])


def test_closing_fills_single_cell_gaps_but_keeps_big_holes():
    m = np.ones((20, 36), bool)
    m[5, 7] = False
    m[10:16, 20:28] = False
    closed = close_wrapped(m, 1)
    assert closed[5, 7]
    assert not closed[12:14, 22:26].any()


def test_finds_the_missing_patch_with_its_position_and_size():
    poses = straight_path()
    # one patch 20 mm long at 60..80 mm, 60 degrees wide around world +y, the camera's up
    pts = tube_points(missing=[(60, 80, 60, 120)])
    finder = HoleFinder(HoleConfig(), scale=20.0)
    report = finder.find(pts, wall_area=2 * np.pi * 20 * 120, poses=poses, frames=np.arange(len(poses)))
    assert len(report.holes) == 1
    h = report.holes[0]
    true_area = 20.0 * np.radians(60) * 20.0
    assert h.area == pytest.approx(true_area, rel=0.25)
    assert h.distance == pytest.approx(70.0, abs=2.0)
    assert h.clock == 12
    s, theta, r, _ = Centreline(poses[:, :3, 3], -poses[:, :3, 1], 1.6, 40.0).unroll(np.array([h.center]))
    assert r[0] == pytest.approx(20.0, abs=1.0)
    assert 0.1 < report.coverage["fraction"] < 1.0
    assert (report.grid == UNSEEN).sum() > 0 and (report.grid == SEEN).sum() > 0


def test_clock_follows_the_camera():
    poses = straight_path()
    finder = HoleFinder(HoleConfig(), scale=20.0)
    # a patch straddling world +x (the tube's angle 0) is on the camera's right: 3 o'clock;
    # one at world -y is below it: 6 o'clock (and the patch across the seam is one hole)
    report = finder.find(
        tube_points(missing=[(50, 70, 0, 30), (50, 70, 330, 360), (80, 95, 255, 285)]),
        1.0,
        poses,
        np.arange(len(poses)),
    )
    assert sorted(h.clock for h in report.holes) == [3, 6]


def test_ids_stay_stable_and_new_holes_get_new_ids():
    poses = straight_path()
    finder = HoleFinder(HoleConfig(), scale=20.0)
    frames = np.arange(len(poses))
    first = finder.find(tube_points(missing=[(40, 60, 0, 40)]), 1.0, poses, frames)
    second = finder.find(tube_points(missing=[(40, 60, 0, 40), (70, 90, 180, 220)]), 1.0, poses, frames + 100)
    ids_first = {h.id for h in first.holes}
    ids_second = {h.id for h in second.holes}
    assert len(ids_first) == 1 and ids_first < ids_second and len(ids_second) == 2
    kept = next(h for h in second.holes if h.id in ids_first)
    assert kept.first_seen_frame == first.holes[0].first_seen_frame


def test_complete_tube_has_no_holes_and_full_coverage():
    poses = straight_path()
    report = HoleFinder(HoleConfig(), scale=20.0).find(tube_points(), 1.0, poses, np.arange(len(poses)))
    assert report.holes == []
    assert report.coverage["fraction"] == pytest.approx(1.0)


def test_a_path_shorter_than_its_two_open_ends_is_not_judged_and_says_so():
    from fusion.holes import coverage_text

    finder = HoleFinder(HoleConfig(), scale=20.0)  # the ends' margins: 2 x 0.8 x 20 = 32 mm
    short = straight_path(n=10, length=30.0)
    report = finder.find(tube_points(length=30.0), 1.0, short, np.arange(len(short)))
    assert report.coverage["judged"] is False and report.holes == []
    assert coverage_text(report.coverage).startswith("not judged yet")
    # a segment shorter than one margin: its holes are reported, its coverage is not a figure
    sliver = straight_path(n=20, length=44.0)
    report = finder.find(tube_points(length=44.0, missing=[(19, 25, 60, 120)]), 1.0, sliver, np.arange(len(sliver)))
    assert report.coverage["judged"] is False and len(report.holes) == 1
    assert 0.0 < report.coverage["judged_length"] < 0.8 * 20.0
    poses = straight_path()
    report = finder.find(tube_points(missing=[(60, 80, 60, 120)]), 1.0, poses, np.arange(len(poses)))
    assert report.coverage["judged"] is True and report.coverage["judged_length"] == pytest.approx(
        120.0 - 32.0, abs=3.0
    )
    assert coverage_text(report.coverage) == f"{100 * report.coverage['fraction']:.0f}%"


def test_travelled_walked_on_from_an_earlier_call_gives_the_same_path():
    from fusion.holes import travelled

    rng = np.random.default_rng(3)
    s = np.concatenate([np.linspace(0, 60, 61), np.linspace(59, 30, 30), np.linspace(31, 100, 70)])
    positions = np.stack([rng.normal(0, 0.3, len(s)), rng.normal(0, 0.3, len(s)), -s], 1)
    full = travelled(positions)
    for n in (40, 75, 120):
        first = travelled(positions[:n]).tolist()
        assert travelled(positions, resume=(n, first)).tolist() == full.tolist()
    finder = HoleFinder(HoleConfig(), scale=20.0)
    ups = np.tile([0.0, 1.0, 0.0], (len(s), 1))
    assert finder.grid_for(positions[:100], ups[:100]).line.poses.tolist() == travelled(positions[:100]).tolist()
    assert finder.grid_for(positions, ups).line.poses.tolist() == full.tolist()  # walked on from pose 100
    moved = positions.copy()
    moved[10, 0] += 5.0  # an earlier pose changed: walked again from the start
    assert finder.grid_for(moved, ups).line.poses.tolist() == travelled(moved).tolist()
