"""Each reader against small fixtures that encode its dataset's published conventions."""

import json
import shutil

import cv2
import numpy as np
import pytest

from colde_core.geometry import axis_angle_to_matrix, make_pose, matrix_to_quat
from colde_core.readers import (
    C3VDSequence,
    ColdeSequence,
    DatasetError,
    ImageFolderSequence,
    SimCol3DSequence,
    VideoSequence,
    open_sequence,
)
from colde_core.readers.c3vd import OmniCamera
from colde_core.readers.simcol3d import unity_to_opencv
from colde_core.seqio import decode_depth, encode_depth


def rgb_image(w, h, value=0):
    rng = np.random.default_rng(value)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


# ---------------------------------------------------------------- colde-seq


def test_colde_seq_round_trip(phantom_seq):
    root, cfg, _ = phantom_seq
    seq = open_sequence(root)
    assert isinstance(seq, ColdeSequence) and len(seq) == cfg.frames
    assert seq.has_depth and seq.has_normals and seq.has_poses and seq.mesh_path and seq.surveyed_path
    f = seq[5]
    assert f.rgb.shape == (cfg.height, cfg.width, 3) and f.rgb.dtype == np.uint8
    assert f.depth_mm.dtype == np.float32 and 1.0 < np.median(f.depth_mm[f.depth_mm > 0]) < 100.0
    n = np.linalg.norm(f.normals[f.depth_mm > 0], axis=1)
    assert np.abs(n - 1).max() < 1e-3
    assert np.array_equal(seq.rgb(5), f.rgb)  # the image alone, without decoding depth and normals
    with pytest.raises(IndexError, match="out of range"):
        seq.rgb(cfg.frames)


def test_depth_encoding_is_the_contracts():
    d = np.array([[0.0, 50.0, 100.0, 100.1, np.nan]])
    raw = encode_depth(d)
    assert raw.tolist() == [[0, 32768, 65535, 0, 0]]  # round(50 / 100 * 65535) = 32768
    assert np.allclose(decode_depth(raw)[0, :3], [0, 50.0, 100.0], atol=0.0016)


@pytest.fixture
def seq_copy(phantom_seq, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(phantom_seq[0], root)
    return root


def test_missing_camera_json_names_the_file(seq_copy):
    (seq_copy / "camera.json").unlink()
    with pytest.raises(DatasetError, match=r"camera.json: missing"):
        ColdeSequence(seq_copy)


def test_bad_camera_json_names_the_field(seq_copy):
    meta = json.loads((seq_copy / "camera.json").read_text())
    del meta["K"]
    (seq_copy / "camera.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"camera.json: camera.K: missing"):
        ColdeSequence(seq_copy)
    (seq_copy / "camera.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"camera.json: not valid JSON"):
        ColdeSequence(seq_copy)


def test_gap_in_numbering_names_the_frame(seq_copy):
    (seq_copy / "rgb" / "000004.png").unlink()
    with pytest.raises(DatasetError, match=r"gap: expected frame 4, found 000005.png"):
        ColdeSequence(seq_copy)


def test_size_that_disagrees_names_the_file(seq_copy):
    cv2.imwrite(str(seq_copy / "rgb" / "000007.png"), rgb_image(50, 40))
    seq = ColdeSequence(seq_copy)
    with pytest.raises(DatasetError, match=r"000007.png: image is 50 x 40, expected 160 x 128"):
        seq[7]


def test_unreadable_image_names_the_file(seq_copy):
    (seq_copy / "depth" / "000003.png").write_bytes(b"not a png")
    seq = ColdeSequence(seq_copy)
    with pytest.raises(DatasetError, match=r"depth/000003.png: not a readable image"):
        seq[3]


def test_pose_count_that_disagrees(seq_copy):
    lines = (seq_copy / "poses.txt").read_text().splitlines()
    (seq_copy / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DatasetError, match=r"poses.txt: has 29 poses for 30 frames"):
        ColdeSequence(seq_copy)


def test_missing_ground_truth_file_is_a_count_mismatch(seq_copy):
    (seq_copy / "normals" / "000029.png").unlink()
    with pytest.raises(DatasetError, match=r"normals: has 29 files for 30 frames"):
        ColdeSequence(seq_copy)


# ---------------------------------------------------------------- C3VD


def write_c3vd(root, poses, w=64, h=48, a=(40.0, 0.0, 0.0, 0.0), affine=(1.0, 0.0, 0.0)):
    root.mkdir(parents=True)
    (root / "cam.txt").write_text(" ".join(str(x) for x in (w, h, 31.5, 23.5, *a, *affine)))
    lines = []
    for i, T in enumerate(poses):
        cv2.imwrite(str(root / f"{i:04d}_color.png"), rgb_image(w, h, i))
        depth = np.full((h, w), 25.0)
        cv2.imwrite(str(root / f"{i:04d}_depth.tiff"), encode_depth(depth))
        lines.append(",".join(f"{x:.9f}" for x in T.T.ravel()))  # column-major, as C3VD writes it
    (root / "pose.txt").write_text("\n".join(lines) + "\n")


def test_c3vd_poses_transposed_depth_scaled_calibration_read(tmp_path):
    rng = np.random.default_rng(0)
    poses = [make_pose(axis_angle_to_matrix(rng.normal(size=3)), rng.normal(size=3) * 10) for _ in range(3)]
    write_c3vd(tmp_path / "cecum_t1_a", poses)
    seq = open_sequence(tmp_path / "cecum_t1_a")
    assert isinstance(seq, C3VDSequence) and len(seq) == 3
    assert np.allclose(seq[1].T_world_cam, poses[1], atol=1e-8)
    f = seq[0]
    # no distortion (a2..a4 = 0, identity affine): the pinhole camera is the calibration itself
    assert np.isclose(seq.intrinsics.fx, 40.0) and np.isclose(seq.intrinsics.cx, 31.5)
    assert np.allclose(f.depth_mm[5:-5, 5:-5], 25.0, atol=0.002)
    assert np.array_equal(f.rgb[5:-5, 5:-5], rgb_image(64, 48, 0)[5:-5, 5:-5, ::-1])  # written as BGR
    assert np.array_equal(seq.rgb(2), seq[2].rgb) and np.array_equal(
        seq.rgb(-1), seq[2].rgb
    )  # image alone, same pixels


def test_c3vd_omnidirectional_projection_follows_the_polynomial(tmp_path):
    root = tmp_path / "cal"
    root.mkdir()
    (root / "cam.txt").write_text("640 480 320 240 300 -0.0005 0.000001 0 1.01 0.02 0.0")
    cam = OmniCamera(root / "cam.txt")
    ray = np.array([0.4, -0.3, 1.0])
    u, v = cam.project(ray)
    # back from the pixel: sensor point, then the polynomial gives the ray's z
    A = np.array([[1.01, 0.02], [0.0, 1.0]])
    xs, ys = np.linalg.solve(A, [u - 320, v - 240])
    rho = np.hypot(xs, ys)
    z = 300 - 0.0005 * rho**2 + 0.000001 * rho**3
    assert np.allclose(np.array([xs, ys, z]) / z, ray / ray[2], atol=1e-3)


def test_c3vd_bad_input(tmp_path):
    poses = [np.eye(4)] * 2
    write_c3vd(tmp_path / "s", poses)
    (tmp_path / "s" / "pose.txt").write_text("1,2,3\n")
    with pytest.raises(DatasetError, match=r"pose.txt:1: expected 16 values"):
        C3VDSequence(tmp_path / "s")
    (tmp_path / "s" / "cam.txt").unlink()
    with pytest.raises(DatasetError, match=r"no C3VD calibration found"):
        C3VDSequence(tmp_path / "s")


# ---------------------------------------------------------------- SimCol3D


def write_simcol(scene, positions_cm, quats, w=40, h=40, depth_raw=None):
    frames = scene / "Frames_S1"
    frames.mkdir(parents=True)
    (scene / "cam.txt").write_text("20 0 19.5 0 20 19.5 0 0 1")
    (scene / "SavedPosition_S1.txt").write_text("\n".join(" ".join(map(str, p)) for p in positions_cm) + "\n")
    (scene / "SavedRotationQuaternion_S1.txt").write_text("\n".join(" ".join(map(str, q)) for q in quats) + "\n")
    for i in range(len(positions_cm)):
        cv2.imwrite(str(frames / f"FrameBuffer_{i:04d}.png"), rgb_image(w, h, i))
        raw = depth_raw if depth_raw is not None else np.full((h, w), 32768, np.uint16)
        cv2.imwrite(str(frames / f"Depth_{i:04d}.png"), raw)
    return frames


def test_simcol3d_units_and_handedness(tmp_path):
    q_yaw = matrix_to_quat(axis_angle_to_matrix([0, np.pi / 2, 0]))
    q_pitch = matrix_to_quat(axis_angle_to_matrix([0.3, 0, 0]))
    frames = write_simcol(
        tmp_path / "SyntheticColon_I", [[1, 2, 3], [0, 0, 0], [0, 0, 0]], [[0, 0, 0, 1], q_yaw, q_pitch]
    )
    seq = open_sequence(frames)
    assert isinstance(seq, SimCol3DSequence) and len(seq) == 3
    T = seq[0].T_world_cam
    assert np.allclose(T[:3, 3], [10, -20, 30])  # cm -> mm, Unity's y up -> our y down
    assert np.allclose(T[:3, :3], np.eye(3))
    R = seq[1].T_world_cam[:3, :3]
    assert np.isclose(np.linalg.det(R), 1.0)
    # mirroring y keeps a rotation about y and reverses rotations about x (and z)
    assert np.allclose(R, axis_angle_to_matrix([0, np.pi / 2, 0]), atol=1e-9)
    assert np.allclose(seq[2].T_world_cam[:3, :3], axis_angle_to_matrix([-0.3, 0, 0]), atol=1e-9)
    assert np.allclose(seq[0].depth_mm, 32768 / 65535 * 200.0, atol=1e-3)  # 0..20 cm
    assert np.allclose(seq.intrinsics.K, [[20, 0, 19.5], [0, 20, 19.5], [0, 0, 1]])
    assert np.array_equal(seq.rgb(1), seq[1].rgb)


def test_simcol3d_conversion_maps_points_consistently():
    rng = np.random.default_rng(4)
    q = rng.normal(size=4)
    p_cm = rng.normal(size=3)
    T_cv = unity_to_opencv(p_cm, q)
    from colde_core.geometry import quat_to_matrix

    P = make_pose(quat_to_matrix(q), p_cm * 10)
    point_cam_unity = rng.normal(size=3)
    world_unity = P[:3, :3] @ point_cam_unity + P[:3, 3]
    flip = np.array([1, -1, 1])
    assert np.allclose(T_cv[:3, :3] @ (flip * point_cam_unity) + T_cv[:3, 3], flip * world_unity)


def test_simcol3d_bad_input(tmp_path):
    frames = write_simcol(tmp_path / "SyntheticColon_II", [[0, 0, 0]] * 3, [[0, 0, 0, 1]] * 2)
    with pytest.raises(DatasetError, match=r"3 positions and 2 rotations for 3 frames"):
        SimCol3DSequence(frames)


# ---------------------------------------------------------------- video and image folders


def test_video_file_reader(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for i in range(6):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    seq = open_sequence(path)
    assert isinstance(seq, VideoSequence) and len(seq) == 6 and seq.fps == 25.0
    assert seq.intrinsics_guessed and seq.intrinsics.width == 64
    frames = list(seq)
    assert [f.index for f in frames] == list(range(6))
    assert abs(int(frames[3].rgb.mean()) - 120) <= 3
    assert abs(int(seq[4].rgb.mean()) - 160) <= 3
    assert abs(int(seq.rgb(4).mean()) - 160) <= 3  # the base class's rgb(): through the frame
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"width": 32, "height": 24, "K": [[20, 0, 16], [0, 20, 12], [0, 0, 1]]}))
    with pytest.raises(DatasetError, match=r"frames are 64 x 48 but the camera says 32 x 24"):
        VideoSequence(path, camera=cam)
    with pytest.raises(DatasetError, match=r"no such video file"):
        VideoSequence(tmp_path / "none.mp4")


def test_image_folder_natural_order(tmp_path):
    for i in (1, 2, 10):
        cv2.imwrite(str(tmp_path / f"frame{i}.png"), np.full((20, 30, 3), i, np.uint8))
    seq = open_sequence(tmp_path)
    assert isinstance(seq, ImageFolderSequence)
    assert [int(seq[i].rgb[0, 0, 0]) for i in range(3)] == [1, 2, 10]
    cv2.imwrite(str(tmp_path / "frame11.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"frame11.png: image is 10 x 10, expected 30 x 20"):
        ImageFolderSequence(tmp_path)[3]


def test_open_sequence_on_nothing(tmp_path):
    with pytest.raises(DatasetError, match=r"no such file or folder"):
        open_sequence(tmp_path / "missing")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match=r"not a video file"):
        open_sequence(tmp_path / "notes.txt")
