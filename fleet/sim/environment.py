"""An *environment* of the simulated door world: a distribution of building styles, as data.

An ``Environment`` holds ranges and weights, never pixels: colour ranges of walls, floors,
ceilings and doors, texture and door-style mixes, lighting, camera, clutter and sensor
settings. ``fleet.sim.render.render_frame`` draws one frame from it. It is saved as a JSON
file, so a new building is described without code (see fleet/sim/README.md).

Conventions of the fields:
- a *range* is ``[lo, hi]`` (uniform draw, lo <= hi);
- a *colour list* is a list of HSV boxes ``[[h_lo, h_hi], [s_lo, s_hi], [v_lo, v_hi]]``, hue in
  degrees 0-360 (wrapping allowed, e.g. [340, 380]), saturation and value 0-1; one box is picked
  uniformly, then a colour uniformly inside it;
- a *weights* dict maps names to non-negative weights (normalised when drawn); the allowed
  names are in ``CHOICES``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ENV_DIR", "GENERAL_SEGMENTS", "TARGET_ENVIRONMENTS", "CHOICES", "EnvironmentSpecError",
           "Environment", "list_environments", "load_environment"]

ENV_DIR = Path(__file__).resolve().parent / "environments"

# The general domain (the analogue of DeepDoors2 + Gibson) and the shifted target buildings.
GENERAL_SEGMENTS: tuple[str, ...] = ("house1", "house2", "house3", "house4", "house5")
TARGET_ENVIRONMENTS: tuple[str, ...] = ("e1_dark_corridor", "e2_wood_apartment", "e3_glass_office", "e4_bright_hospital")

# Allowed keys of every weights field.
CHOICES: dict[str, tuple[str, ...]] = {
    "wall_textures": ("plain", "stucco", "stripes", "wood", "concrete", "tiles"),
    "floor_textures": ("plain", "tiles", "wood", "carpet"),
    "ceiling_textures": ("plain", "tiles"),
    "door_styles": ("flush", "panel2", "panel4", "glass", "wood", "metal"),
    "distractor_types": ("cabinet", "wardrobe", "window", "picture", "glass_partition", "panel"),
    "occluder_types": ("post", "blob", "bar", "corner"),
}


class EnvironmentSpecError(ValueError):
    """An environment file or value that cannot be used; the message says which field and why."""


def _hsv(h0, h1, s0, s1, v0, v1) -> list:
    return [[h0, h1], [s0, s1], [v0, v1]]


@dataclass
class Environment:
    """Style distribution of one building (defaults: a broad, middle-of-the-road house)."""

    name: str = "custom"
    description: str = ""
    seed: int = 0  # mixed into every frame seed so two environments never share frames

    # layout
    corridor_prob: float = 0.3
    room_width: list = field(default_factory=lambda: [3.0, 7.0])  # metres
    room_depth: list = field(default_factory=lambda: [3.5, 8.0])
    corridor_width: list = field(default_factory=lambda: [1.6, 2.6])
    corridor_length: list = field(default_factory=lambda: [8.0, 24.0])
    ceiling_height: list = field(default_factory=lambda: [2.5, 3.1])

    # surfaces
    wall_colors: list = field(default_factory=lambda: [_hsv(0, 360, 0.0, 0.35, 0.55, 0.95)])
    wall_textures: dict = field(default_factory=lambda: {"plain": 3, "stucco": 2, "stripes": 1, "wood": 0.5, "concrete": 1, "tiles": 0.3})
    floor_colors: list = field(default_factory=lambda: [_hsv(15, 45, 0.2, 0.6, 0.25, 0.7), _hsv(0, 360, 0.0, 0.2, 0.3, 0.8)])
    floor_textures: dict = field(default_factory=lambda: {"plain": 1, "tiles": 2, "wood": 2, "carpet": 1})
    ceiling_colors: list = field(default_factory=lambda: [_hsv(0, 360, 0.0, 0.08, 0.75, 0.98)])
    ceiling_textures: dict = field(default_factory=lambda: {"plain": 2, "tiles": 1})
    skirting_prob: float = 0.5
    handrail_prob: float = 0.05

    # doors
    doors_per_frame: list = field(default_factory=lambda: [0.1, 0.35, 0.3, 0.17, 0.08])  # weights of 0..4
    door_colors: list = field(default_factory=lambda: [
        _hsv(20, 40, 0.35, 0.75, 0.25, 0.65),  # wood browns
        _hsv(0, 360, 0.0, 0.1, 0.75, 0.97),  # white / light grey
        _hsv(0, 360, 0.1, 0.6, 0.2, 0.7),  # painted
    ])
    door_styles: dict = field(default_factory=lambda: {"flush": 2, "panel2": 2, "panel4": 2, "glass": 0.7, "wood": 1.5, "metal": 0.7})
    door_wall_blend: list = field(default_factory=lambda: [0.0, 0.3])  # 1 = door colour equals the wall's
    door_gloss: list = field(default_factory=lambda: [0.0, 0.25])
    door_width: list = field(default_factory=lambda: [0.78, 1.0])
    door_height: list = field(default_factory=lambda: [1.95, 2.15])
    frame_colors: list = field(default_factory=lambda: [_hsv(0, 360, 0.0, 0.1, 0.8, 0.97), _hsv(20, 40, 0.3, 0.7, 0.2, 0.55)])
    frame_width: list = field(default_factory=lambda: [0.04, 0.1])
    frame_contrast: list = field(default_factory=lambda: [0.5, 1.0])  # 0 = frame colour equals the wall's
    open_prob: float = 0.45
    open_angle: list = field(default_factory=lambda: [20.0, 110.0])  # degrees the leaf is swung
    interior_colors: list = field(default_factory=lambda: [_hsv(0, 360, 0.0, 0.4, 0.45, 0.95)])
    interior_gain: list = field(default_factory=lambda: [0.8, 1.2])  # brightness of the room behind

    # lighting / exposure
    exposure: list = field(default_factory=lambda: [0.85, 1.2])
    ambient: list = field(default_factory=lambda: [0.45, 0.75])
    falloff_dist: list = field(default_factory=lambda: [5.0, 14.0])  # metres to half brightness
    light_tint: list = field(default_factory=lambda: [-0.08, 0.08])  # <0 cool, >0 warm
    vignette: list = field(default_factory=lambda: [0.0, 0.3])
    haze: list = field(default_factory=lambda: [0.0, 0.05])  # washes colours towards white
    shadow_prob: float = 0.4

    # camera (robot height)
    camera_height: list = field(default_factory=lambda: [0.5, 1.2])
    camera_tilt: list = field(default_factory=lambda: [-6.0, 10.0])  # degrees, + looks up
    camera_roll: list = field(default_factory=lambda: [-2.0, 2.0])
    camera_fov: list = field(default_factory=lambda: [58.0, 78.0])  # horizontal degrees
    camera_yaw: list = field(default_factory=lambda: [-35.0, 35.0])

    # clutter
    distractor_rate: float = 1.2  # mean door-like distractors per frame (Poisson)
    distractor_types: dict = field(default_factory=lambda: {"cabinet": 2, "wardrobe": 1.5, "window": 1.5, "picture": 2, "glass_partition": 0.5, "panel": 1})
    occluder_prob: float = 0.3
    occluder_types: dict = field(default_factory=lambda: {"post": 1, "blob": 1, "bar": 1, "corner": 1})

    # sensor
    noise_sigma: list = field(default_factory=lambda: [1.0, 5.0])  # 0-255 units
    blur_prob: float = 0.3
    blur_sigma: list = field(default_factory=lambda: [0.4, 1.2])
    motion_blur_prob: float = 0.1
    jpeg_prob: float = 0.5
    jpeg_quality: list = field(default_factory=lambda: [55, 95])

    # ------------------------------------------------------------------ files
    @classmethod
    def from_dict(cls, data: dict, where: str = "environment") -> Environment:
        """Build from a dict (missing fields take the defaults); EnvironmentSpecError if invalid."""
        if not isinstance(data, dict):
            raise EnvironmentSpecError(f"{where}: an environment must be a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise EnvironmentSpecError(f"{where}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        env = cls(**data)
        env.validate(where)
        return env

    @classmethod
    def from_json(cls, path: str | Path) -> Environment:
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except OSError as e:
            raise EnvironmentSpecError(f"{p}: cannot read environment file ({e.strerror or e})") from None
        except json.JSONDecodeError as e:
            raise EnvironmentSpecError(f"{p}: not valid JSON ({e})") from None
        return cls.from_dict(data, str(p))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self, path: str | Path) -> Path:
        """Write atomically (a temporary file renamed into place)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        os.replace(tmp, p)
        return p

    def fingerprint(self) -> str:
        """Hash of the canonical JSON: identical styles -> identical fingerprint (cache key)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    # ------------------------------------------------------------------ checks
    def validate(self, where: str = "environment") -> None:
        tag = f"{where}: "
        if not isinstance(self.name, str) or not self.name:
            raise EnvironmentSpecError(tag + "'name' must be a non-empty string")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise EnvironmentSpecError(tag + f"'seed' must be a non-negative integer, got {self.seed!r}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("name", "description", "seed"):
                continue
            if f.name.endswith("_prob"):
                if not _is_num(v) or not 0.0 <= v <= 1.0:
                    raise EnvironmentSpecError(tag + f"'{f.name}' must be a probability in [0, 1], got {v!r}")
            elif f.name in CHOICES:
                _check_weights(v, CHOICES[f.name], tag + f"'{f.name}'")
            elif f.name.endswith("_colors"):
                _check_colors(v, tag + f"'{f.name}'")
            elif f.name == "doors_per_frame":
                if not isinstance(v, list) or len(v) != 5 or not all(_is_num(x) and x >= 0 for x in v) or sum(v) <= 0:
                    raise EnvironmentSpecError(tag + "'doors_per_frame' must be 5 non-negative weights (for 0..4 doors), not all zero")
            elif f.name == "distractor_rate":
                if not _is_num(v) or not 0 <= v <= 10:
                    raise EnvironmentSpecError(tag + f"'distractor_rate' must be a number in [0, 10], got {v!r}")
            else:
                _check_range(v, tag + f"'{f.name}'")
        for name, lo, hi in _BOUNDS:
            r = getattr(self, name)
            if r[0] < lo or r[1] > hi:
                raise EnvironmentSpecError(tag + f"'{name}' must lie within [{lo}, {hi}], got {r}")


# Physical limits of ranges (so a typo like camera_fov [60, 700] is an error, not a strange image).
_BOUNDS = [
    ("room_width", 1.5, 30), ("room_depth", 2.0, 40), ("corridor_width", 1.0, 6), ("corridor_length", 3.0, 80),
    ("ceiling_height", 2.2, 6), ("door_wall_blend", 0, 1), ("door_gloss", 0, 1), ("door_width", 0.5, 2.0),
    ("door_height", 1.6, 2.35), ("frame_width", 0.0, 0.25), ("frame_contrast", 0, 1), ("open_angle", 5, 120),
    ("interior_gain", 0, 3), ("exposure", 0.05, 4), ("ambient", 0, 1), ("falloff_dist", 0.5, 100),
    ("light_tint", -0.5, 0.5), ("vignette", 0, 1), ("haze", 0, 0.8), ("camera_height", 0.2, 2.0),
    ("camera_tilt", -30, 30), ("camera_roll", -15, 15), ("camera_fov", 30, 120), ("camera_yaw", -80, 80),
    ("noise_sigma", 0, 60), ("blur_sigma", 0, 5), ("jpeg_quality", 5, 100),
]


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_range(v, tag: str) -> None:
    if not isinstance(v, (list, tuple)) or len(v) != 2 or not all(_is_num(x) for x in v) or v[0] > v[1]:
        raise EnvironmentSpecError(f"{tag} must be a range [lo, hi] of numbers with lo <= hi, got {v!r}")


def _check_weights(v, allowed: tuple[str, ...], tag: str) -> None:
    if not isinstance(v, dict) or not v:
        raise EnvironmentSpecError(f"{tag} must be an object of weights over {', '.join(allowed)}")
    bad = sorted(set(v) - set(allowed))
    if bad:
        raise EnvironmentSpecError(f"{tag}: unknown choice(s) {', '.join(bad)}; allowed: {', '.join(allowed)}")
    if not all(_is_num(x) and x >= 0 for x in v.values()) or sum(v.values()) <= 0:
        raise EnvironmentSpecError(f"{tag}: weights must be non-negative numbers, not all zero")


def _check_colors(v, tag: str) -> None:
    if not isinstance(v, list) or not v:
        raise EnvironmentSpecError(f"{tag} must be a non-empty list of HSV boxes [[h_lo,h_hi],[s_lo,s_hi],[v_lo,v_hi]]")
    for box in v:
        if not isinstance(box, list) or len(box) != 3:
            raise EnvironmentSpecError(f"{tag}: each colour must be [[h_lo,h_hi],[s_lo,s_hi],[v_lo,v_hi]], got {box!r}")
        for r in box:
            _check_range(r, tag)
        if not (0 <= box[1][0] and box[1][1] <= 1 and 0 <= box[2][0] and box[2][1] <= 1):
            raise EnvironmentSpecError(f"{tag}: saturation and value must lie in [0, 1], got {box!r}")


# ---------------------------------------------------------------------- lookup
def list_environments() -> list[str]:
    """Names of the environment files shipped in fleet/sim/environments/."""
    return sorted(p.stem for p in ENV_DIR.glob("*.json"))


def load_environment(name_or_path: str | Path | Environment) -> Environment:
    """A bare name (e.g. ``house1``) loads fleet/sim/environments/<name>.json; anything else is
    a JSON file path. EnvironmentSpecError (a ValueError) with a clear message otherwise."""
    if isinstance(name_or_path, Environment):
        return name_or_path
    s = str(name_or_path)
    p = Path(s)
    if not p.suffix and os.sep not in s and "/" not in s:
        shipped = ENV_DIR / f"{s}.json"
        if shipped.exists():
            return Environment.from_json(shipped)
        if not p.exists():
            raise EnvironmentSpecError(f"unknown environment {s!r}; shipped: {', '.join(list_environments())} (or give a JSON file path)")
    if not p.exists():
        raise EnvironmentSpecError(f"{p}: no such environment file")
    return Environment.from_json(p)
