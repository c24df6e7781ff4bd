"""fusion.direct: a frame's motion from the last frame with depth, by aligning the images."""

import numpy as np

from colde_core.geometry import invert_pose
from colde_core.readers import open_sequence
from fusion.direct import align
from fusion.tracking import rotation_deg


def _errors(T, truth):
    step = float(np.linalg.norm(truth[:3, 3]))
    return float(np.linalg.norm(T[:3, 3] - truth[:3, 3])) / step, rotation_deg(T[:3, :3].T @ truth[:3, :3])


def test_the_motion_two_frames_on_is_found_from_none(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    K = seq.intrinsics.K
    moved, turned, true_turn = [], [], []
    for i in (4, 10, 16, 22):
        ref, cur = seq[i], seq[i + 2]
        truth = invert_pose(cur.T_world_cam) @ ref.T_world_cam
        found = align(ref.depth_mm, ref.rgb, cur.rgb, K, np.eye(4))
        m, t = _errors(found.T_cur_ref, truth)
        moved.append(m)
        turned.append(t)
        true_turn.append(rotation_deg(truth[:3, :3]))
        assert found.share > 0.9
        assert found.residual < 0.05
    # from no motion at all (an error of the whole step): within 40% of the step, and of the
    # rotation (1.2-1.6 degrees) within half, each
    assert max(moved) < 0.4 and all(t < 0.5 * r for t, r in zip(turned, true_turn)), (moved, turned, true_turn)


def test_an_image_the_depth_does_not_explain_leaves_a_large_residual(phantom_seq):
    path, _, _ = phantom_seq
    seq = open_sequence(path)
    ref, cur = seq[10], seq[12]
    K = seq.intrinsics.K
    good = align(ref.depth_mm, ref.rgb, cur.rgb, K, np.eye(4))
    bad = align(ref.depth_mm, ref.rgb, np.ascontiguousarray(cur.rgb[::-1]), K, np.eye(4))
    assert bad.residual > 2 * good.residual


def test_the_motion_found_from_a_guess_that_is_not_quite_rigid_is_rigid(phantom_seq):
    """The live answers feed each motion back into the next frame's guess: a guess with rounding in
    its rotation must come back rigid, or the error doubles a frame (``fusion.live.compose``)."""
    from fusion.live import compose

    path, _, _ = phantom_seq
    seq = open_sequence(path)
    ref, cur = seq[10], seq[12]
    guess = np.eye(4)
    guess[:3, :3] *= 1 + 1e-6  # a rotation block off SO(3), as long chains of float products drift
    found = align(ref.depth_mm, ref.rgb, cur.rgb, seq.intrinsics.K, guess).T_cur_ref
    assert np.abs(found[:3, :3] @ found[:3, :3].T - np.eye(3)).max() < 1e-9
    chained = compose(found, guess)
    assert np.abs(chained[:3, :3] @ chained[:3, :3].T - np.eye(3)).max() < 1e-9
