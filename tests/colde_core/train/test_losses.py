"""The paper's objectives and masks, each checked with numbers."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from colde_core import geometry as npgeo
from colde_core.train import losses as L
from colde_core.train.geometry import (
    backproject,
    pose_from_axis_angle,
    project,
    to_grid,
    warp,
)

H, W = 24, 32
K = torch.tensor([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])
K_inv = torch.linalg.inv(K)


def plane_depth(n, d):
    """z-depth of the plane n . X = d seen through K (B=1)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    rays = K_inv @ torch.stack([u.flatten(), v.flatten(), torch.ones(H * W)])
    return (d / (torch.tensor(n) @ rays)).view(1, 1, H, W)


def test_identical_images_give_zero_appearance_loss():
    img = torch.rand(2, 3, H, W)
    assert L.photometric_loss(img, img, 0.85).abs().max() < 1e-6
    other = (img + 0.2).clamp(0, 1)
    assert L.photometric_loss(other, img, 0.85).mean() > 0.02
    # alpha as the paper writes it: (1 - alpha) L1 + alpha / 2 (1 - SSIM); a constant shift keeps SSIM near 1
    flat_a, flat_b = torch.full((1, 3, H, W), 0.5), torch.full((1, 3, H, W), 0.6)
    assert torch.allclose(
        L.photometric_loss(flat_a, flat_b, 0.85),
        torch.full((1, 1, H, W), 0.15 * 0.1 + 0.425 * (1 - (2 * 0.3 + 1e-4) / (0.61 + 1e-4))),
        atol=2e-4,
    )


def test_known_rigid_motion_warps_exactly():
    depth = plane_depth([0.1, -0.2, 1.0], 30.0)
    T_s_t = pose_from_axis_angle(torch.tensor([[0.02, -0.03, 0.01]]), torch.tensor([[0.5, -0.3, 1.0]]))
    pix, z = project(backproject(depth, K_inv), K, T_s_t)
    # the same projection with the numpy geometry of colde_core
    T = T_s_t[0].double().numpy()
    pts = npgeo.transform_points(T, npgeo.backproject(depth[0, 0].double().numpy(), K.double().numpy()))
    uv, zz = npgeo.project(pts, K.double().numpy())
    assert np.allclose(pix[0].numpy(), uv, atol=1e-3) and np.allclose(z[0, 0].numpy(), zz, atol=1e-4)
    # a source image linear in (u, v) is sampled exactly by bilinear interpolation
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    source = (0.01 * u + 0.02 * v + 0.1).expand(1, 3, H, W)
    expected = 0.01 * pix[..., 0] + 0.02 * pix[..., 1] + 0.1
    warped = warp(source, to_grid(pix, H, W))
    inside = L.valid_mask(pix, z, H, W)[0, 0].bool()
    assert inside.float().mean() > 0.7
    assert (warped[0, 0] - expected[0])[inside].abs().max() < 1e-5


def test_plane_normals_are_orthogonal_to_its_surface_vectors():
    n = torch.tensor([0.2, -0.3, -1.0])
    n = n / n.norm()
    depth = plane_depth(n.tolist(), -25.0)
    normals = n.view(1, 3, 1, 1).expand(1, 3, H, W)
    assert L.orthogonality_loss(normals, depth, K_inv) < 1e-4
    tilted = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, H, W)
    assert L.orthogonality_loss(tilted, depth, K_inv) > 0.1


def test_rotated_normal_field_gives_zero_normal_consistency():
    N_t = torch.nn.functional.normalize(torch.randn(2, 3, H, W), dim=1)
    R = pose_from_axis_angle(torch.tensor([[0.3, -0.2, 0.5], [0.0, 0.4, 0.0]]), torch.zeros(2, 3))[:, :3, :3]
    N_s = (R @ N_t.view(2, 3, -1)).view(2, 3, H, W)
    assert L.normal_consistency_loss(N_s, N_t, R).abs().max() < 1e-5
    assert L.normal_consistency_loss(N_t, N_t, R).mean() > 0.1


def test_depth_consistency_is_normalised_difference():
    d = torch.full((1, 1, 4, 4), 5.0)
    assert L.depth_consistency_loss(d, d).abs().max() == 0
    assert torch.allclose(L.depth_consistency_loss(d, 2 * d), torch.full_like(d, 1 / 3))


def test_feature_similarity_and_smoothness_vanish_on_agreement():
    f = torch.rand(2, 1, H, W) * 7.0
    assert L.feature_similarity_loss(f, f, 0.85).abs().max() < 1e-5
    assert L.feature_similarity_loss(torch.rand(2, 1, H, W), f, 0.85).mean() > 0.05
    img = torch.rand(1, 3, H, W)
    assert L.smoothness_loss(torch.full((1, 1, H, W), 3.0), img) == 0
    assert L.smoothness_loss(torch.rand(1, 1, H, W) + 1, img) > 0


def test_specular_mask_excludes_exactly_bright_unsaturated_pixels():
    img = torch.zeros(1, 3, 1, 5)
    img[0, :, 0, 0] = torch.tensor([1.0, 1.0, 1.0])  # white highlight: specular
    img[0, :, 0, 1] = torch.tensor([0.95, 0.8, 0.78])  # bright, saturation 0.18: specular
    img[0, :, 0, 2] = torch.tensor([1.0, 0.3, 0.2])  # bright red mucosa: kept
    img[0, :, 0, 3] = torch.tensor([0.5, 0.5, 0.5])  # grey but dim: kept
    img[0, :, 0, 4] = torch.tensor([0.89, 0.89, 0.89])  # just below the value threshold: kept
    assert L.specular_mask(img, 0.9, 0.25)[0, 0, 0].tolist() == [0, 0, 1, 1, 1]


def test_valid_mask_excludes_exactly_projections_outside_the_view():
    pix = torch.tensor([[[[0.0, 0.0], [-0.01, 5.0], [W - 1.0, H - 1.0], [W - 0.99, 3.0], [5.0, H - 0.5]]]])
    z = torch.tensor([[[[1.0, 1.0, 1.0, 1.0, 1.0]]]])
    assert L.valid_mask(pix, z, H, W)[0, 0, 0].tolist() == [1, 0, 1, 0, 0]
    behind = torch.tensor([[[[-1.0, 1.0, 1.0, 1.0, 1.0]]]])
    assert L.valid_mask(pix, behind, H, W)[0, 0, 0].tolist() == [0, 0, 1, 0, 0]


def test_auto_mask_drops_pixels_a_static_camera_explains():
    reproj = torch.tensor([[[[0.1, 0.5]], [[0.3, 0.4]]]])  # (B=1, S=2, 1, 2)
    identity = torch.tensor([[[[0.2, 0.1]], [[0.9, 0.9]]]])
    # pixel 0: warped 0.1 beats unwarped 0.2 -> kept; pixel 1: unwarped 0.1 beats warped 0.4 -> masked
    assert L.auto_mask(reproj, identity)[0, 0].tolist() == [[1.0, 0.0]]


def test_total_loss_combines_terms_with_mask_and_weights():
    ones = torch.ones(1, 1, 2, 2)
    mask = torch.tensor([[[[1.0, 1.0], [0.0, 0.0]]]])
    photo = torch.tensor([[[[0.2, 0.4], [100.0, 100.0]]]])  # masked pixels must not count
    loss = L.total_loss(
        photo, ones, 2 * ones, 3 * ones, torch.tensor(0.5), torch.tensor(0.25), mask, (0.1, 0.1, 0.1, 0.5, 0.01)
    )
    expected = 0.3 + 0.1 * 1 + 0.1 * 2 + 0.1 * 3 + 0.5 * 0.5 + 0.01 * 0.25
    assert torch.isclose(loss, torch.tensor(expected))
    switched_off = L.total_loss(photo, None, None, None, None, None, mask, (0.1, 0.1, 0.1, 0.5, 0.01))
    assert torch.isclose(switched_off, torch.tensor(0.3))
    assert torch.equal(L.combined_mask(mask, ones, None), mask)


def test_ssim_box_filter_equals_monodepth2s_average_pooling():
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(2, 3, 17, 23, generator=g), torch.rand(2, 3, 17, 23, generator=g)
    xp, yp = (torch.nn.functional.pad(t, (1, 1, 1, 1), mode="reflect") for t in (x, y))
    pool = lambda t: torch.nn.functional.avg_pool2d(t, 3, 1)
    mu_x, mu_y = pool(xp), pool(yp)
    sx, sy, sxy = pool(xp * xp) - mu_x**2, pool(yp * yp) - mu_y**2, pool(xp * yp) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    ref = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2) / ((mu_x**2 + mu_y**2 + c1) * (sx + sy + c2))).clamp(-1, 1)
    assert torch.allclose(L.ssim(x, y), ref, atol=1e-5)
    assert float(L.ssim(x, x).min()) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("sources", [1, 2, 3])
def test_argmin_over_sources_matches_torch_and_breaks_ties_to_the_first(sources):
    g = torch.Generator().manual_seed(sources)
    x = torch.randint(0, 4, (2, sources, 9, 11), generator=g).float()  # many ties
    assert torch.equal(L.argmin_sources(x), x.argmin(1, keepdim=True))
    assert torch.equal(L.argmin_sources(torch.zeros(1, sources, 3, 3)), torch.zeros(1, 1, 3, 3, dtype=torch.long))


def test_supervised_posenet_is_taught_both_directions_against_the_matching_truth():
    # the source of each sample is drawn from t - gap and t + gap, and its own truth is the target:
    # taught on (t, t - gap) alone, a PoseNet learns the one way a withdrawal steps
    from colde_core.train.supervised import SupervisedWeights, Truth, supervised_loss

    torch.manual_seed(0)
    B, H, W = 8, 8, 8
    target = torch.full((B, 3, H, W), 0.5)
    sources = torch.stack([torch.full((B, 3, H, W), 0.2), torch.full((B, 3, H, W), 0.8)], 1)  # t - gap, t + gap
    T = torch.eye(4).repeat(B, 2, 1, 1)
    T[:, 0, 2, 3], T[:, 1, 2, 3] = 30.0, -30.0  # mm: the earlier camera ahead, the later one behind
    seen = []

    def pose_net(tgt, src):  # answers the truth of whichever source it is given
        later = src.mean(dim=(1, 2, 3)) > 0.5
        seen.extend(later.tolist())
        out = torch.eye(4).repeat(len(src), 1, 1)
        out[:, 2, 3] = torch.where(later, -3.0, 3.0)  # units of 10 mm
        return out

    def depth_net(tgt, with_normals=False):
        return {0: torch.ones(len(tgt), 1, H, W)}, None, None

    truth = Truth(torch.full((B, 1, H, W), 10.0), torch.zeros(B, 3, H, W), T)
    _, terms = supervised_loss(depth_net, pose_net, target, sources, truth, SupervisedWeights(normal=0.0, gradient=0.0))
    assert 0 < sum(seen) < B  # both directions in one batch of 8
    assert terms["pose"] == pytest.approx(0.0, abs=1e-6)  # each answer scored against its own source's truth


def test_the_edge_term_reads_the_folds_steps_and_ignores_scale():
    from colde_core.train.supervised import edge_loss, truth_edges

    gt = torch.full((1, 1, 16, 16), 2.0)
    gt[..., 8:] = 4.0  # a fold's step between columns 7 and 8
    valid = gt > 0
    edges = truth_edges(gt, valid)
    assert edges[0, 0, 0].nonzero().flatten().tolist() == [6, 7, 8, 9]  # the step, one pixel grown each side
    assert float(edge_loss(3.0 * gt, gt, valid)) == pytest.approx(0.0, abs=1e-6)  # any scale: no error
    blurred = gt.clone()
    blurred[..., 7:9] = 3.0  # the step smeared over two pixels
    assert float(edge_loss(blurred, gt, valid)) > 0.1
