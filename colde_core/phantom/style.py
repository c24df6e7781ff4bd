"""Rendering styles: how a phantom clip looks (light, optics, sensor, mucosa) and what its
colon is shaped like, as named presets and as a seeded random draw for training data.

A style is a set of overrides on the phantom's configs. ``classic`` is the renderer's own
defaults (the look of every split rendered before styles existed). ``random`` draws every
knob from the ranges in :func:`random_style`; ``hold_out`` removes one mucosa family from the
draw, so that a named style of that family is a look no training clip had
(leave-one-style-out evaluation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Mucosa families: linear base albedo ranges (r, g, b) a draw picks from.
FAMILIES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "pink": ((0.72, 0.22, 0.17), (0.86, 0.33, 0.26)),
    "red": ((0.60, 0.10, 0.08), (0.75, 0.18, 0.14)),
    "pale": ((0.80, 0.45, 0.38), (0.92, 0.60, 0.52)),
    "orange": ((0.82, 0.36, 0.10), (0.95, 0.50, 0.18)),
}


@dataclass
class Style:
    """Overrides for PhantomConfig's parts; an empty part keeps that part's defaults."""

    name: str
    camera: dict = field(default_factory=dict)
    """PhantomConfig fields: width, height, hfov_deg."""
    appearance: dict = field(default_factory=dict)
    texture: dict = field(default_factory=dict)
    colon: dict = field(default_factory=dict)
    path: dict = field(default_factory=dict)
    family: str = "pink"

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "family": self.family,
            "camera": self.camera,
            "appearance": self.appearance,
            "texture": self.texture,
            "colon": self.colon,
            "path": self.path,
        }


def _named() -> dict[str, Style]:
    return {
        "classic": Style("classic"),
        # Paler mucosa, two lights beside the lens with spot cones, small sharp highlights, 100 degrees.
        "pale": Style(
            "pale",
            camera={"hfov_deg": 100.0},
            appearance={
                "lights": ((-3.0, 0.0, 0.0, 1.0), (3.0, 0.0, 0.0, 1.0)),
                "spot_exponent": 2.0,
                "specular_strength": 1.5,
                "shininess": 400.0,
                "gamma": 2.0,
                "white_balance": (1.0, 1.05, 1.1),
            },
            texture={"base_rgb": (0.88, 0.55, 0.47), "vessel_contrast": 0.3, "mottling": 0.06},
            family="pale",
        ),
        # Orange mucosa as in game-engine simulators: three lights, flatter falloff, a tone curve, JPEG.
        "orange": Style(
            "orange",
            camera={"hfov_deg": 120.0},
            appearance={
                "lights": ((0.0, -3.5, 0.0, 1.0), (-3.0, 1.8, 0.0, 0.8), (3.0, 1.8, 0.0, 0.8)),
                "falloff_exponent": 1.6,
                "spot_exponent": 1.0,
                "tone_contrast": 0.35,
                "vignetting": 0.6,
                "jpeg_quality": 70,
                "specular_strength": 3.5,
                "shininess": 120.0,
            },
            texture={
                "base_rgb": (0.90, 0.42, 0.13),
                "vessel_count_per_100mm": 20.0,
                "vessel_contrast": 0.55,
                "mottle_scale_mm": 1.2,
            },
            family="orange",
        ),
        # A wide-angle scope: 150 degrees of barrel distortion and the round black border.
        "wide": Style(
            "wide",
            camera={"hfov_deg": 150.0},
            appearance={
                "distortion": ("opencv", (-0.30, 0.08, 0.0, 0.0, -0.01)),
                "border": 0.98,
                "lights": ((0.0, -2.5, 0.0, 1.0), (0.0, 2.5, 0.0, 1.0)),
                "spot_exponent": 0.5,
            },
        ),
    }


NAMED = tuple(_named())
STYLES = (*NAMED, "random")


def random_style(rng: np.random.Generator, hold_out: str | None = None) -> Style:
    """One draw of every rendering and geometry knob (the training distribution)."""
    families = [f for f in FAMILIES if f != hold_out]
    if not families:
        raise ValueError(f"hold_out {hold_out!r} leaves no mucosa family to draw from")
    family = str(rng.choice(families))
    lo, hi = (np.array(v) for v in FAMILIES[family])
    base = tuple(float(x) for x in lo + (hi - lo) * rng.random(3))
    n_lights = int(rng.integers(1, 4))
    lights = []
    for k in range(n_lights):
        a = 2 * np.pi * k / n_lights + rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.0, 4.5) if n_lights > 1 else rng.uniform(0.0, 2.0)
        lights.append((float(r * np.cos(a)), float(r * np.sin(a)), 0.0, float(rng.uniform(0.6, 1.0))))
    hfov = float(rng.uniform(70.0, 150.0))
    aspect = float(rng.choice([4 / 3, 1.286, 16 / 10, 1.0]))
    width = int(rng.choice([224, 256, 288, 320]))
    height = int(round(width / aspect / 2) * 2)
    distortion = None
    if rng.random() < 0.4:
        k1 = float(rng.uniform(-0.35, -0.05))
        distortion = ("opencv", (k1, float(rng.uniform(0.0, 0.1)), 0.0, 0.0, 0.0))
    appearance = {
        "lights": tuple(lights),
        "spot_exponent": float(rng.choice([0.0, rng.uniform(0.5, 4.0)])),
        "falloff_exponent": float(rng.uniform(1.5, 2.3)),
        "specular_strength": float(rng.uniform(0.5, 4.0)),
        "shininess": float(np.exp(rng.uniform(np.log(60), np.log(500)))),
        "vignetting": float(rng.uniform(0.1, 0.7)),
        "exposure_target": float(rng.uniform(0.25, 0.5)),
        "gamma": float(rng.uniform(1.8, 2.6)),
        "tone_contrast": float(rng.uniform(0.0, 0.4)),
        "white_balance": tuple(float(x) for x in rng.uniform(0.85, 1.15, 3)),
        "read_noise": float(rng.uniform(0.002, 0.015)),
        "shot_noise": float(rng.uniform(0.005, 0.03)),
        "jpeg_quality": int(rng.integers(40, 96)) if rng.random() < 0.5 else None,
        "motion_blur": int(rng.choice([1, 1, 2, 3])),
        "flicker": float(rng.choice([0.0, rng.uniform(0.0, 0.1)])),
        "distortion": distortion,
        "border": float(rng.uniform(0.9, 1.1)) if rng.random() < 0.35 else None,
    }
    texture = {
        "base_rgb": base,
        "mottling": float(rng.uniform(0.04, 0.2)),
        "mottle_scale_mm": float(rng.uniform(0.3, 1.5)),
        "vessel_count_per_100mm": float(rng.uniform(5.0, 70.0)),
        "vessel_contrast": float(rng.uniform(0.15, 0.65)),
        "wet_scale_mm": float(rng.uniform(0.6, 3.0)),
        "mucus": float(rng.choice([0.0, rng.uniform(0.0, 0.4)])),
    }
    return Style(
        f"random-{family}",
        {"width": width, "height": height, "hfov_deg": hfov},
        appearance,
        texture,
        random_geometry(rng),
        random_path(rng),
        family,
    )


def random_geometry(rng: np.random.Generator) -> dict:
    """ColonConfig overrides spanning what real colons show (issue: the harder phantom)."""
    d_lo = float(rng.uniform(25.0, 55.0))
    return {
        "diameter_mm": (d_lo, min(70.0, d_lo + rng.uniform(5.0, 20.0))),
        "fold_spacing_mm": (float(rng.uniform(15.0, 22.0)), float(rng.uniform(25.0, 40.0))),
        "fold_height": (float(rng.uniform(0.15, 0.3)), float(rng.uniform(0.3, 0.42))),
        "fold_width_mm": float(rng.uniform(1.0, 4.0)),
        "fold_lean": float(rng.uniform(0.0, 0.8)),
        "fold_extent": (float(rng.uniform(0.4, 0.8)), 1.0),
        "bend_radius_mm": float(rng.uniform(30.0, 120.0)),
        "ovality": float(rng.uniform(0.0, 0.3)),
        "collapse": float(rng.choice([0.0, rng.uniform(0.0, 0.3)])),
        "diverticula_per_100mm": float(rng.choice([0.0, rng.uniform(0.0, 3.0)])),
    }


def hard_geometry(rng: np.random.Generator) -> dict:
    """The harder half of ``random_geometry``: folds deep (30-42% of the radius), thin, leaning
    over, close together and often incomplete; bends down to 30 mm; oval or partly collapsed
    lumen; diverticula; a withdrawal that turns back (the hard split: never tuned on)."""
    d_lo = float(rng.uniform(25.0, 55.0))
    return {
        "diameter_mm": (d_lo, min(70.0, d_lo + rng.uniform(5.0, 20.0))),
        "fold_spacing_mm": (float(rng.uniform(15.0, 18.0)), float(rng.uniform(20.0, 30.0))),
        "fold_height": (float(rng.uniform(0.25, 0.32)), float(rng.uniform(0.36, 0.42))),
        "fold_width_mm": float(rng.uniform(1.0, 2.5)),
        "fold_lean": float(rng.uniform(0.4, 0.8)),
        "fold_extent": (float(rng.uniform(0.4, 0.7)), 1.0),
        "bend_radius_mm": float(rng.uniform(30.0, 60.0)),
        "ovality": float(rng.uniform(0.1, 0.3)),
        "collapse": float(rng.uniform(0.0, 0.3)),
        "diverticula_per_100mm": float(rng.uniform(1.0, 3.0)),
    }


GEOMETRIES = ("style", "random", "hard")
"""``style``: the colon and path the style gives; ``random`` / ``hard``: drawn from the seed."""


def draw_geometry(name: str, seed: int) -> tuple[dict, dict]:
    """(colon overrides, path overrides) for a geometry name, from the seed's own stream."""
    if name not in GEOMETRIES:
        raise ValueError(f"unknown geometry {name!r}; choose from {', '.join(GEOMETRIES)}")
    if name == "style":
        return {}, {}
    rng = np.random.default_rng([seed, 11])
    colon = random_geometry(rng) if name == "random" else hard_geometry(rng)
    path = random_path(rng)
    if name == "hard":
        path["reversals"] = int(rng.choice([0, 1]))
    return colon, path


def random_path(rng: np.random.Generator) -> dict:
    return {"speed_mm_s": float(rng.uniform(5.0, 11.0)), "reversals": int(rng.choice([0, 0, 1]))}


def resolve_style(name: str, seed: int, hold_out: str | None = None) -> Style:
    """A named style, or ``random`` drawn from the seed (its own stream: the colon's are unchanged)."""
    if name == "random":
        return random_style(np.random.default_rng([seed, 7]), hold_out)
    named = _named()
    if name not in named:
        raise ValueError(f"unknown style {name!r}; choose from {', '.join(STYLES)}")
    return named[name]
