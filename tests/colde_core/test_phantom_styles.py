"""Rendering styles and the harder geometry: what each knob changes, and what it must not."""

import json

import numpy as np
import pytest

from colde_core.phantom import PhantomConfig, simulate
from colde_core.phantom.camera_path import PathConfig, build_path
from colde_core.phantom.colon import ColonConfig, build_colon, fold_section
from colde_core.phantom.simulate import build_phantom
from colde_core.phantom.style import FAMILIES, NAMED, random_style, resolve_style
from colde_core.readers import ColdeSequence

SMALL = dict(frames=4, width=96, height=80)


def _frame(cfg: PhantomConfig, index: int = 2):
    styled, _ = cfg.styled()
    return build_phantom(styled).render_frame(index)


def test_classic_is_the_unstyled_renderer():
    a, _ = build_phantom(PhantomConfig(seed=1, **SMALL)).render_frame(2)
    b, _ = _frame(PhantomConfig(seed=1, style="classic", **SMALL))
    assert np.array_equal(a.depth_mm, b.depth_mm)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max() <= 1  # float rounding of the light sum


@pytest.mark.parametrize("name", [n for n in NAMED if n != "classic"])
def test_each_named_style_changes_the_look(name):
    a, _ = _frame(PhantomConfig(seed=1, **SMALL))
    b, _ = _frame(PhantomConfig(seed=1, style=name, **SMALL))
    assert np.abs(a.rgb.astype(float).mean((0, 1)) - b.rgb.astype(float).mean((0, 1))).max() > 3.0


def test_random_style_is_seeded_and_hold_out_is_never_drawn():
    assert resolve_style("random", 5).to_json() == resolve_style("random", 5).to_json()
    assert resolve_style("random", 5).to_json() != resolve_style("random", 6).to_json()
    drawn = {random_style(np.random.default_rng(s), hold_out="orange").family for s in range(60)}
    assert "orange" not in drawn and drawn == set(FAMILIES) - {"orange"}
    fovs = [random_style(np.random.default_rng(s)).camera["hfov_deg"] for s in range(60)]
    assert 70 <= min(fovs) < 90 and 130 < max(fovs) <= 150
    with pytest.raises(ValueError, match="unknown style"):
        resolve_style("sepia", 1)


def test_border_blacks_out_the_corners_and_has_no_truth_there(tmp_path):
    cfg = PhantomConfig(seed=2, frames=3, width=96, height=80, style="wide")
    simulate(cfg, tmp_path / "wide", progress=False)
    meta = json.loads((tmp_path / "wide" / "camera.json").read_text())
    cx, cy, r = meta["mask"]["circle"]
    assert meta["distortion"]["model"] == "opencv" and meta["distortion"]["coeffs"][0] < 0
    frame = ColdeSequence(tmp_path / "wide")[1]
    v, u = np.mgrid[0:80, 0:96]
    outside = (u - cx) ** 2 + (v - cy) ** 2 > (r + 1) ** 2
    assert outside.sum() > 100
    assert frame.rgb[outside].max() == 0 and frame.depth_mm[outside].max() == 0
    assert (frame.depth_mm[~outside] > 0).mean() > 0.9


def test_offset_lights_and_jpeg_change_the_image_not_the_truth():
    base = PhantomConfig(seed=1, **SMALL)
    lit = PhantomConfig(
        seed=1,
        overrides={
            "appearance.lights": [[-4, 0, 0, 1], [4, 0, 0, 1]],
            "appearance.spot_exponent": 2.0,
            "appearance.jpeg_quality": 40,
        },
        **SMALL,
    )
    a, _ = _frame(base)
    b, _ = _frame(lit)
    assert np.array_equal(a.depth_mm, b.depth_mm)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() > 2.0
    with pytest.raises(ValueError, match="unknown key"):
        PhantomConfig(seed=1, overrides={"appearance.glow": 1}, **SMALL).styled()


def _axial(colon):
    """Each vertex's position along its ring's tangent, relative to the ring centre (R, S)."""
    S = colon.segments_around
    v = colon.vertices.reshape(colon.rings, S, 3) - colon.centreline[:, None, :]
    return np.einsum("rsk,rk->rs", v, colon.frames[:, :, 0])


def test_leaning_folds_overhang_and_classic_folds_do_not():
    plain = build_colon(ColonConfig(length_mm=200), seed=4)
    leaning = build_colon(ColonConfig(length_mm=200, fold_lean=0.8, fold_height=(0.35, 0.42)), seed=4)
    s = np.arange(plain.rings)[:, None] * plain.ring_spacing_mm
    # overhang: walking along the colon, the wall goes back along the axis somewhere
    back = lambda c: (np.diff(s + _axial(c), axis=0) < 0).mean()
    assert back(plain) == 0.0
    assert back(leaning) > 0.005
    # the same radii: leaning moves the wall along the axis only
    assert np.allclose(
        np.linalg.norm(plain.vertices - np.repeat(plain.centreline, plain.segments_around, 0), axis=1).mean(),
        np.linalg.norm(leaning.vertices - np.repeat(leaning.centreline, leaning.segments_around, 0), axis=1).mean(),
        rtol=0.02,
    )


def test_fold_profiles_change_a_folds_section_not_where_it_stands():
    x = np.linspace(-12.0, 12.0, 4801)
    reach = lambda p, level, side: np.abs(
        x[side * x >= 0][p[side * x >= 0] >= level]
    ).max()  # crest to where it falls below
    gauss = fold_section(x, 2.0, "gaussian", np.random.default_rng(0))
    assert reach(gauss, 0.5, 1) == pytest.approx(reach(gauss, 0.5, -1), abs=0.01)
    for seed in range(4):  # skewed: one flank about 4x the other, toward either end
        skew = fold_section(x, 2.0, "skewed", np.random.default_rng(seed))
        ratio = reach(skew, 0.5, 1) / reach(skew, 0.5, -1)
        assert max(ratio, 1 / ratio) > 3.5
    flat = fold_section(x, 2.0, "plateau", np.random.default_rng(0))
    assert reach(flat, 0.9, 1) > 2.0 * reach(gauss, 0.9, 1)  # a flat top
    assert reach(flat, 0.1, 1) < 1.5 * reach(gauss, 0.1, 1)  # and steep sides
    with pytest.raises(ValueError, match="fold_profile"):
        fold_section(x, 2.0, "sawtooth", np.random.default_rng(0))
    # in a colon: the folds stand where the classic ones do, with another section
    radius = lambda c: np.linalg.norm(
        c.vertices.reshape(c.rings, c.segments_around, 3) - c.centreline[:, None], axis=-1
    ).min(axis=1)
    plain, mixed = (build_colon(ColonConfig(length_mm=200, fold_profile=k), seed=4) for k in ("gaussian", "mixed"))
    crests = lambda r: np.nonzero((r[1:-1] < r[:-2]) & (r[1:-1] <= r[2:]) & (r[1:-1] < 0.8 * np.median(r)))[0]
    a, b = crests(radius(plain)), crests(radius(mixed))
    assert len(a) >= 5
    assert np.abs(a[:, None] - b[None, :]).min(axis=1).max() * plain.ring_spacing_mm < 3.0
    assert np.abs(radius(plain) - radius(mixed)).max() > 1.0


def test_geometry_knobs_shape_the_lumen():
    plain = build_colon(ColonConfig(length_mm=200), seed=4)
    oval = build_colon(ColonConfig(length_mm=200, ovality=0.3), seed=4)
    pockets = build_colon(ColonConfig(length_mm=200, diverticula_per_100mm=3.0), seed=4)
    radius = lambda c: np.linalg.norm(
        c.vertices.reshape(c.rings, c.segments_around, 3) - c.centreline[:, None], axis=-1
    )
    spread = lambda r: np.median(r.max(1) / r.min(1))
    assert spread(radius(oval)) > spread(radius(plain)) * 1.3
    assert (radius(pockets) - radius(plain)).max() > 4.0  # side pockets reach out of the wall


def test_a_reversal_goes_back_over_seen_wall_then_withdraws_again():
    colon = build_colon(ColonConfig(length_mm=300), seed=4)
    path = build_path(PathConfig(reversals=1), colon, 20.0, seed=4)
    ds = np.diff(path.s_mm)
    assert (ds > 0).sum() * 0.01 * 8.0 > 20.0  # pushed back in over more than 2 cm
    assert path.s_mm[-1] < path.s_mm[0] - 50.0  # and the withdrawal still goes on
