"""The shipped environments, written as overrides of the ``Environment`` defaults.

The JSON files in fleet/sim/environments/ are generated from this module
(``python -m fleet.sim.presets``) and are the source of truth at run time; edit a JSON file to
describe a new building, or add an entry here and regenerate.

General domain (analogue of DeepDoors2 + Gibson): five segments, each a broad style mix.
Targets: four buildings, each consistent within itself and at or beyond the tails of the
general distribution (see fleet/sim/README.md for what shifts in each).
"""
from __future__ import annotations

import sys
from pathlib import Path

from fleet.sim.environment import ENV_DIR, Environment

__all__ = ["hsv", "WOOD", "WHITE", "PRESETS", "build", "write_all"]


def hsv(h0, h1, s0, s1, v0, v1) -> list:
    return [[h0, h1], [s0, s1], [v0, v1]]


WOOD = hsv(18, 40, 0.35, 0.75, 0.2, 0.6)
WHITE = hsv(0, 360, 0.0, 0.08, 0.8, 0.97)

PRESETS: dict[str, dict] = {
    # ------------------------------------------------------------------ general segments
    "house1": dict(
        description="General segment: warm family houses - beige/pastel walls, wood and panelled doors, wood floors, mostly rooms.",
        seed=101, corridor_prob=0.2,
        wall_colors=[hsv(20, 60, 0.05, 0.35, 0.65, 0.95), hsv(0, 360, 0.0, 0.25, 0.6, 0.92)],
        wall_textures={"plain": 3, "stucco": 2, "stripes": 1.5, "wood": 0.3},
        floor_textures={"wood": 3, "carpet": 1, "tiles": 1},
        door_colors=[WOOD, WHITE, hsv(20, 40, 0.15, 0.4, 0.55, 0.85)],
        door_styles={"panel2": 2, "panel4": 3, "wood": 2, "flush": 1, "glass": 0.5},
        light_tint=[0.0, 0.1], distractor_types={"cabinet": 2, "wardrobe": 2, "window": 2, "picture": 3, "panel": 0.5},
    ),
    "house2": dict(
        description="General segment: modern flats - white and grey walls, white flush doors, tiled floors, cool light.",
        seed=102, corridor_prob=0.35,
        wall_colors=[hsv(0, 360, 0.0, 0.1, 0.7, 0.97), hsv(180, 240, 0.02, 0.15, 0.5, 0.85)],
        wall_textures={"plain": 4, "stucco": 1, "concrete": 1},
        floor_textures={"tiles": 3, "plain": 1, "wood": 1},
        floor_colors=[hsv(0, 360, 0.0, 0.15, 0.4, 0.9), hsv(20, 40, 0.2, 0.5, 0.3, 0.6)],
        door_colors=[WHITE, hsv(0, 360, 0.0, 0.1, 0.3, 0.7), WOOD],
        door_styles={"flush": 4, "glass": 1.5, "panel2": 1, "metal": 0.5},
        frame_contrast=[0.35, 1.0], light_tint=[-0.1, 0.02],
        distractor_types={"cabinet": 2, "wardrobe": 1.5, "window": 2, "picture": 1, "glass_partition": 1, "panel": 1.5},
    ),
    "house3": dict(
        description="General segment: colourful painted interiors - saturated walls and doors, carpet, mixed light.",
        seed=103, corridor_prob=0.25,
        wall_colors=[hsv(0, 360, 0.25, 0.6, 0.45, 0.9)],
        wall_textures={"plain": 2, "stucco": 2, "stripes": 2},
        floor_textures={"carpet": 2, "wood": 1, "tiles": 1},
        floor_colors=[hsv(0, 360, 0.1, 0.5, 0.2, 0.7)],
        door_colors=[hsv(0, 360, 0.3, 0.8, 0.25, 0.8), WHITE, WOOD],
        door_styles={"panel2": 2, "panel4": 2, "flush": 2, "wood": 1},
        light_tint=[-0.05, 0.12], exposure=[0.75, 1.2],
    ),
    "house4": dict(
        description="General segment: schools and public buildings - corridors, concrete and tiles, metal and painted doors, fluorescent light.",
        seed=104, corridor_prob=0.6, corridor_length=[10.0, 30.0],
        wall_colors=[hsv(0, 360, 0.0, 0.2, 0.5, 0.9), hsv(30, 60, 0.1, 0.35, 0.55, 0.85)],
        wall_textures={"concrete": 2, "plain": 2, "tiles": 1},
        floor_textures={"tiles": 3, "plain": 1},
        door_colors=[hsv(0, 360, 0.2, 0.7, 0.25, 0.7), hsv(0, 360, 0.0, 0.1, 0.35, 0.8), WOOD],
        door_styles={"metal": 2, "flush": 3, "glass": 1.5, "wood": 1},
        door_gloss=[0.05, 0.4], handrail_prob=0.2, exposure=[0.7, 1.25], ambient=[0.35, 0.7],
        falloff_dist=[4.0, 12.0], noise_sigma=[2.0, 7.0],
        distractor_types={"window": 2, "panel": 2, "picture": 1, "cabinet": 1, "glass_partition": 1},
    ),
    "house5": dict(
        description="General segment: everything broadly randomised (any colour, texture, style, light).",
        seed=105, corridor_prob=0.4,
        wall_colors=[hsv(0, 360, 0.0, 0.5, 0.35, 0.97)],
        door_colors=[hsv(0, 360, 0.0, 0.8, 0.15, 0.95), WOOD],
        door_wall_blend=[0.0, 0.45], frame_contrast=[0.3, 1.0], door_gloss=[0.0, 0.4],
        exposure=[0.65, 1.35], ambient=[0.3, 0.75], falloff_dist=[3.5, 14.0], haze=[0.0, 0.1],
        noise_sigma=[1.0, 9.0], distractor_rate=1.6, occluder_prob=0.4, camera_fov=[55.0, 85.0],
    ),
    # ------------------------------------------------------------------ targets
    "e1_dark_corridor": dict(
        description="Target: dimly lit corridor at night - strong light falloff, glossy dark metal/flush doors, dark rooms behind open doors, high sensor noise.",
        seed=201, corridor_prob=0.95, corridor_width=[1.8, 2.6], corridor_length=[10.0, 24.0],
        wall_colors=[hsv(20, 50, 0.05, 0.25, 0.45, 0.75)], wall_textures={"plain": 2, "concrete": 2},
        floor_colors=[hsv(0, 360, 0.0, 0.15, 0.2, 0.45)], floor_textures={"tiles": 2, "plain": 1},
        ceiling_colors=[hsv(0, 360, 0.0, 0.05, 0.5, 0.7)],
        door_colors=[hsv(200, 240, 0.2, 0.6, 0.15, 0.4), hsv(0, 30, 0.3, 0.7, 0.15, 0.4), hsv(0, 360, 0.0, 0.1, 0.2, 0.5)],
        door_styles={"metal": 3, "flush": 3, "panel2": 1},
        door_gloss=[0.35, 0.8], frame_colors=[hsv(0, 360, 0.0, 0.1, 0.35, 0.75)],
        interior_colors=[hsv(0, 360, 0.0, 0.3, 0.3, 0.7)], interior_gain=[0.45, 0.8],
        exposure=[0.6, 0.85], ambient=[0.2, 0.38], falloff_dist=[3.5, 7.0], vignette=[0.25, 0.5],
        light_tint=[0.05, 0.18], noise_sigma=[8.0, 16.0], blur_prob=0.4, jpeg_quality=[45, 80],
        distractor_rate=0.8, distractor_types={"panel": 2, "window": 1, "picture": 1, "cabinet": 1},
    ),
    "e2_wood_apartment": dict(
        description="Target: wood-panelled apartment at dusk, seen by a low robot - walls, doors and frames in the same wood tones (doors barely stand out), warm dim lamps and a noisy, blurry camera 0.25-0.45 m above the floor behind furniture, dark rooms behind open doors, wood wardrobes everywhere.",
        seed=202, corridor_prob=0.25,
        wall_colors=[hsv(22, 34, 0.45, 0.65, 0.35, 0.55)], wall_textures={"wood": 5, "plain": 0.5},
        floor_colors=[hsv(20, 35, 0.4, 0.7, 0.2, 0.45)], floor_textures={"wood": 3, "carpet": 1},
        ceiling_colors=[hsv(25, 40, 0.1, 0.3, 0.6, 0.8)],
        door_colors=[hsv(22, 34, 0.45, 0.65, 0.33, 0.55)], door_styles={"wood": 4, "flush": 2, "panel2": 0.5},
        door_wall_blend=[0.8, 1.0], frame_colors=[hsv(22, 34, 0.45, 0.65, 0.3, 0.5)], frame_contrast=[0.0, 0.12],
        frame_width=[0.02, 0.05], skirting_prob=0.2, light_tint=[0.12, 0.22],
        exposure=[0.7, 0.9], ambient=[0.3, 0.5], falloff_dist=[3.5, 7.0],
        interior_colors=[hsv(20, 40, 0.3, 0.6, 0.2, 0.45)], interior_gain=[0.4, 0.7],
        camera_height=[0.25, 0.45], camera_tilt=[2.0, 14.0], occluder_prob=0.55,
        noise_sigma=[4.0, 10.0], blur_prob=0.5, jpeg_quality=[45, 80],
        distractor_rate=2.2, distractor_types={"wardrobe": 4, "cabinet": 3, "panel": 2, "picture": 1, "window": 0.5},
    ),
    "e3_glass_office": dict(
        description="Target: open-plan office - glass partitions with door-like mullions, glass doors, many cabinets and panels, grey carpet, cool light.",
        seed=203, corridor_prob=0.35, room_width=[5.0, 10.0], room_depth=[6.0, 12.0],
        wall_colors=[hsv(0, 360, 0.0, 0.06, 0.75, 0.95), hsv(190, 230, 0.03, 0.12, 0.6, 0.85)],
        wall_textures={"plain": 4, "concrete": 1},
        floor_colors=[hsv(200, 240, 0.02, 0.15, 0.3, 0.55)], floor_textures={"carpet": 3, "tiles": 1},
        ceiling_textures={"tiles": 3, "plain": 1},
        door_colors=[hsv(0, 360, 0.0, 0.08, 0.55, 0.9), hsv(200, 230, 0.05, 0.2, 0.4, 0.7)],
        door_styles={"glass": 5, "flush": 1, "metal": 1},
        frame_colors=[hsv(0, 360, 0.0, 0.05, 0.3, 0.6)], door_gloss=[0.1, 0.4],
        interior_colors=[hsv(0, 360, 0.0, 0.1, 0.65, 0.95)],
        light_tint=[-0.14, -0.04], distractor_rate=3.5,
        distractor_types={"glass_partition": 5, "cabinet": 2, "wardrobe": 2, "panel": 2, "window": 1.5, "picture": 0.5},
        doors_per_frame=[0.12, 0.4, 0.3, 0.13, 0.05],
    ),
    "e4_bright_hospital": dict(
        description="Target: bright hospital ward - white and pale green walls, pale wide doors, handrails, overexposed camera with washed-out colours.",
        seed=204, corridor_prob=0.6, corridor_width=[2.2, 3.2],
        wall_colors=[hsv(0, 360, 0.0, 0.06, 0.85, 1.0), hsv(120, 170, 0.05, 0.2, 0.8, 0.95)],
        wall_textures={"plain": 4, "tiles": 1},
        floor_colors=[hsv(0, 360, 0.0, 0.1, 0.7, 0.95), hsv(150, 200, 0.05, 0.2, 0.6, 0.85)],
        floor_textures={"plain": 2, "tiles": 2},
        ceiling_colors=[WHITE], ceiling_textures={"tiles": 2, "plain": 1},
        door_colors=[hsv(0, 360, 0.0, 0.08, 0.7, 0.92), hsv(150, 210, 0.1, 0.3, 0.55, 0.85)],
        door_styles={"flush": 3, "glass": 2, "metal": 1.5},
        door_width=[0.9, 1.3], frame_colors=[hsv(0, 360, 0.0, 0.1, 0.4, 0.75)], frame_contrast=[0.4, 0.9],
        handrail_prob=0.75, interior_colors=[hsv(0, 360, 0.0, 0.1, 0.75, 0.95)], interior_gain=[1.0, 1.3],
        exposure=[1.2, 1.5], ambient=[0.6, 0.85], haze=[0.06, 0.18], light_tint=[-0.06, 0.02],
        noise_sigma=[0.5, 3.0], distractor_rate=1.0,
        distractor_types={"window": 2, "panel": 2, "cabinet": 2, "picture": 0.5},
    ),
}


def build(name: str) -> Environment:
    return Environment.from_dict({"name": name, **PRESETS[name]}, where=f"preset {name}")


def write_all(folder: Path = ENV_DIR) -> list[Path]:
    return [build(name).to_json(folder / f"{name}.json") for name in PRESETS]


if __name__ == "__main__":
    for p in write_all(Path(sys.argv[1]) if len(sys.argv) > 1 else ENV_DIR):
        print(p)
