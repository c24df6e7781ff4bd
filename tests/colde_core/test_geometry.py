import numpy as np
import pytest

from colde_core import tum
from colde_core.geometry import (
    axis_angle_to_matrix,
    backproject,
    invert_pose,
    make_pose,
    matrix_to_quat,
    orthonormalize,
    project,
    quat_to_matrix,
    transform_points,
)
from colde_core.types import Distortion, Intrinsics


def random_pose(rng):
    return make_pose(axis_angle_to_matrix(rng.normal(size=3)), rng.normal(size=3) * 50)


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = axis_angle_to_matrix(rng.normal(size=3) * 2)
        q = matrix_to_quat(R)
        assert q[3] >= 0
        assert np.allclose(quat_to_matrix(q), R, atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)


def test_quaternion_convention_is_xyzw():
    # 90 degrees about z: x axis goes to y axis
    q = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    assert np.allclose(quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0])


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    poses = np.array([random_pose(rng) for _ in range(5)])
    tum.write(tmp_path / "t.txt", range(5), poses)
    lines = (tmp_path / "t.txt").read_text().splitlines()
    assert len(lines) == 5 and all(len(line.split()) == 8 for line in lines)
    assert lines[0].split()[0] == "0"
    idx, back = tum.read(tmp_path / "t.txt")
    assert np.array_equal(idx, np.arange(5))
    assert np.abs(back - poses).max() < 1e-5


def test_tum_bad_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("0 1 2 3 0 0 0 1\n1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.txt:2: expected 8 values"):
        tum.read(p)


def test_backproject_project_inverse_and_pixel_centres():
    K = Intrinsics.from_fov(8, 6, 90).K
    depth = np.full((6, 8), 10.0)
    pts = backproject(depth, K)
    # the centre of pixel (u, v) is at (u, v): the principal point (3.5, 2.5) lies between pixels
    assert np.isclose(K[0, 2], 3.5) and np.isclose(K[1, 2], 2.5)
    uv, z = project(pts, K)
    u, v = np.meshgrid(np.arange(8), np.arange(6))
    assert np.allclose(uv[..., 0], u) and np.allclose(uv[..., 1], v) and np.allclose(z, 10.0)


def test_pose_chain_and_inverse():
    rng = np.random.default_rng(2)
    T_world_a, T_a_b = random_pose(rng), random_pose(rng)
    T_world_b = T_world_a @ T_a_b
    p_b = rng.normal(size=(4, 3))
    assert np.allclose(transform_points(T_world_b, p_b), transform_points(T_world_a, transform_points(T_a_b, p_b)))
    assert np.allclose(invert_pose(T_world_b) @ T_world_b, np.eye(4))


def test_orthonormalize_keeps_a_chain_of_tracked_poses_rigid():
    """A keyframe tracker composes keyframe @ invert_pose(keyframe) @ guess every frame; with a
    rotation slightly off SO(3) (float32 network output) the error triples per frame unless
    each pose is projected back."""
    rng = np.random.default_rng(3)
    step = random_pose(rng)
    step[:3, :3] = step[:3, :3].astype(np.float32)  # what PoseNet's float32 output gives

    def chain(fix):
        T = np.eye(4)
        for _ in range(12):
            guess = T @ step
            T = T @ invert_pose(T) @ guess  # the keyframe is the previous frame
            T = orthonormalize(T) if fix else T
        return np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max()

    assert chain(fix=False) > 1e-3
    assert chain(fix=True) < 1e-12
    T = random_pose(rng)
    assert np.allclose(orthonormalize(T), T)  # a rigid transform is left as it is
    assert np.isclose(np.linalg.det(orthonormalize(T * 1.1)[:3, :3]), 1.0)


def test_intrinsics_scaled_keeps_pixel_centre_convention():
    cam = Intrinsics.from_fov(288, 224, 110)
    half = cam.scaled(144, 112)
    assert np.isclose(half.fx, cam.fx / 2)
    assert np.isclose(half.cx, (144 - 1) / 2) and np.isclose(half.cy, (112 - 1) / 2)
    # 110 degrees horizontal field of view
    assert np.isclose(2 * np.degrees(np.arctan(144 / cam.fx)), 110.0)


def test_intrinsics_and_distortion_reject_bad_values():
    with pytest.raises(ValueError, match="3x3"):
        Intrinsics(10, 10, np.eye(2))
    with pytest.raises(ValueError, match="fx, fy > 0"):
        Intrinsics(10, 10, np.diag([0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="fisheye distortion needs 4"):
        Distortion("fisheye", (0.1, 0.2))
    with pytest.raises(ValueError, match="not one of"):
        Distortion("kannala", (0.1,))
