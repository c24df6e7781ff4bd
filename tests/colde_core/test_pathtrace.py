"""The second image engine (Mitsuba 3): the same truth as the ray cast, an image made another way."""

import numpy as np
import pytest

from colde_core.phantom import PhantomConfig
from colde_core.phantom.simulate import build_phantom

pytest.importorskip("mitsuba", reason="the mitsuba engine is the [render] extra")

SMALL = dict(seed=3, frames=4, width=96, height=80)


def _phantoms(**pathtrace):
    ray, _ = PhantomConfig(**SMALL).styled()
    pt, _ = PhantomConfig(
        **SMALL, engine="mitsuba", overrides={f"pathtrace.{k}": v for k, v in pathtrace.items()}
    ).styled()
    return build_phantom(ray), build_phantom(pt)


def _log_radiance_correlation(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    la, lb = np.log(a[mask].mean(-1) + 1e-4), np.log(b[mask].mean(-1) + 1e-4)
    return float(np.corrcoef(la, lb)[0, 1])


def test_the_truth_is_the_ray_casts_and_the_direct_light_agrees_with_it():
    ray, pt = _phantoms(bounces=2, spp=16, flatness=0.0, scatter_mm=[0.0, 0.0, 0.0])
    a, faces_a = ray.render_frame(2)
    b, faces_b = pt.render_frame(2)
    assert np.array_equal(a.depth_mm, b.depth_mm) and np.array_equal(faces_a, faces_b)
    assert np.array_equal(a.normals, b.normals) and np.allclose(a.T_world_cam, b.T_world_cam)
    T = ray.path.pose(2 / 20 + ray.config.appearance.exposure_time_s)
    hits = ray.renderer.cast(T)
    direct = ray.renderer.shade(hits)
    traced = pt.renderer.shade(pt.renderer.cast(T))
    # Direct light only, no scattering: the path tracer sees what the ray cast lights, pixel by pixel
    assert _log_radiance_correlation(traced, direct, hits.face_ids >= 0) > 0.9
    # and a camera turned half round its axis would not (the sensor's axes are OpenCV's)
    pt.renderer._pose = T @ np.diag([-1.0, -1.0, 1.0, 1.0])
    flipped = pt.renderer.shade(hits)
    assert _log_radiance_correlation(flipped, direct, hits.face_ids >= 0) < 0.5


def test_bounced_light_brightens_the_far_lumen_more_than_the_near_wall():
    _, pt = _phantoms(bounces=2, spp=16)
    _, pt6 = _phantoms(bounces=6, spp=16)
    T = pt.path.pose(0.2)
    hits = pt.renderer.cast(T)
    one, many = pt.renderer.shade(hits).mean(-1), pt6.renderer.shade(pt6.renderer.cast(T)).mean(-1)
    d = hits.depth_mm
    near, far = (d > 0) & (d < np.percentile(d[d > 0], 30)), d > np.percentile(d[d > 0], 80)
    gain_near = many[near].mean() / one[near].mean()
    gain_far = many[far].mean() / one[far].mean()
    assert gain_far > gain_near > 1.0


def test_the_engine_is_deterministic_per_seed_and_refuses_unknown_settings():
    _, a = _phantoms(spp=8)
    _, b = _phantoms(spp=8)
    fa, _ = a.render_frame(1)
    fb, _ = b.render_frame(1)
    assert np.array_equal(fa.rgb, fb.rgb)
    with pytest.raises(ValueError, match="pathtrace: unknown key"):
        PhantomConfig(**SMALL, engine="mitsuba", overrides={"pathtrace.sppp": 4}).styled()
    with pytest.raises(ValueError, match="unknown engine"):
        build_phantom(PhantomConfig(**SMALL, engine="blender"))
