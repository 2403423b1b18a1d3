"""Domain-randomised environments: buildings whose style ranges are themselves drawn at random.

``random_environment(seed)`` returns an ``Environment`` with random colour boxes, texture and
door-style mixes, lighting, camera, clutter and sensor ranges, drawn well beyond the general
segments' ranges. Each seed is one building; its frames are rendered as any environment's
(``fleet.sim.dataset.render_samples``). Nothing here reads the target or evaluation
environment files: the draws are uniform over broad ranges, so a randomised building may
resemble a target's style, but never uses its frames or its file.

Used to pre-train on many buildings (fleet/experiments/anchored_prior.py) and to give a
simulated fleet robots in buildings nobody described by hand.
"""
from __future__ import annotations

import numpy as np

from fleet.sim.environment import CHOICES, Environment

__all__ = ["SEED_OFFSET", "random_environment"]

SEED_OFFSET = 1_000_000  # frame seeds of randomised buildings never meet the shipped ones' (< 1,000)


def _span(r: np.random.Generator, lo: float, hi: float, w_min: float, w_max: float) -> list[float]:
    """A random sub-range of [lo, hi] with a width in [w_min, w_max]."""
    w = r.uniform(w_min, w_max)
    a = r.uniform(lo, max(lo, hi - w))
    return [round(float(a), 4), round(float(min(hi, a + w)), 4)]


def _colours(r: np.random.Generator, n_max: int = 3, s_max: float = 0.8) -> list:
    """1..n_max HSV boxes: a hue window of 30, 60 or 360 degrees, random saturation and value spans."""
    out = []
    for _ in range(int(r.integers(1, n_max + 1))):
        h, width = float(r.uniform(0, 360)), float(r.choice([30.0, 60.0, 360.0]))
        hue = [0.0, 360.0] if width == 360.0 else [round(h, 1), round(h + width, 1)]
        out.append([hue, _span(r, 0.0, s_max, 0.1, 0.4), _span(r, 0.1, 0.98, 0.15, 0.45)])
    return out


def _mix(r: np.random.Generator, names: tuple[str, ...]) -> dict[str, float]:
    """Random weights over ``names`` (Dirichlet, concentration 0.7: often a few dominate)."""
    w = r.dirichlet(np.full(len(names), 0.7)) * 5.0
    return {n: round(float(x), 3) for n, x in zip(names, w)}


def random_environment(seed: int) -> Environment:
    """Building number ``seed`` (>= 0) of the randomised family; the same seed, the same building."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    r = np.random.default_rng([int(seed), 0xD0025])
    e = Environment(name=f"randomised_{seed}", description="domain-randomised building (fleet/sim/randomise.py)",
                    seed=SEED_OFFSET + int(seed))
    e.corridor_prob = round(float(r.uniform(0.0, 1.0)), 3)
    e.wall_colors, e.floor_colors, e.ceiling_colors = _colours(r), _colours(r), _colours(r, 2, 0.3)
    e.door_colors, e.frame_colors, e.interior_colors = _colours(r), _colours(r), _colours(r)
    for name in ("wall_textures", "floor_textures", "ceiling_textures", "door_styles", "distractor_types", "occluder_types"):
        setattr(e, name, _mix(r, CHOICES[name]))
    e.door_wall_blend = _span(r, 0.0, 0.7, 0.1, 0.4)
    e.door_gloss = _span(r, 0.0, 0.9, 0.1, 0.5)
    e.frame_contrast = _span(r, 0.0, 1.0, 0.2, 0.6)
    e.open_prob = round(float(r.uniform(0.2, 0.7)), 3)
    e.exposure = _span(r, 0.45, 1.4, 0.1, 0.4)
    e.ambient = _span(r, 0.15, 0.85, 0.1, 0.3)
    e.falloff_dist = _span(r, 2.0, 18.0, 2.0, 8.0)
    e.light_tint = _span(r, -0.2, 0.2, 0.02, 0.15)
    e.vignette = _span(r, 0.0, 0.6, 0.05, 0.3)
    e.haze = _span(r, 0.0, 0.25, 0.02, 0.1)
    e.shadow_prob = round(float(r.uniform(0.0, 0.8)), 3)
    e.camera_height = _span(r, 0.4, 2.0, 0.2, 0.7)
    e.camera_tilt = _span(r, -15.0, 12.0, 5.0, 15.0)
    e.distractor_rate = round(float(r.uniform(0.3, 3.5)), 3)
    e.occluder_prob = round(float(r.uniform(0.0, 0.6)), 3)
    e.noise_sigma = _span(r, 0.5, 16.0, 1.0, 8.0)
    e.blur_prob = round(float(r.uniform(0.0, 0.7)), 3)
    e.motion_blur_prob = round(float(r.uniform(0.0, 0.4)), 3)
    e.validate()
    return e
