"""`fleet sim list|render|preview|stats`: the simulated door world (fleet/sim/).

Exit codes: 0 ok, 1 runtime failure, 2 bad input (unknown environment, invalid environment
file, bad numbers).
"""
from __future__ import annotations

import argparse
import functools
import sys

from fleet.sim.environment import (
    GENERAL_SEGMENTS,
    TARGET_ENVIRONMENTS,
    EnvironmentSpecError,
    list_environments,
    load_environment,
)

__all__ = ["register", "cmd_list", "cmd_render", "draw_boxes", "cmd_preview", "cmd_stats"]


def register(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB")

    p = verbs.add_parser("list", help="list the shipped environments")
    p.set_defaults(func=cmd_list)

    p = verbs.add_parser("render", help="render frames of an environment into a COCO folder")
    _env_args(p, n=100)
    p.add_argument("--out", required=True, help="output folder (images/ + annotations.json)")
    p.add_argument("--jpeg", action="store_true", help="store images as JPEG (quality 95) instead of PNG")
    p.add_argument("--workers", type=int, default=1, help="rendering processes (default 1)")
    p.set_defaults(func=cmd_render)

    p = verbs.add_parser("preview", help="contact sheet with ground-truth boxes (green closed, red open)")
    _env_args(p, n=24)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--cols", type=int, default=6)
    p.set_defaults(func=cmd_preview)

    p = verbs.add_parser("stats", help="door count, open ratio and box size distribution")
    _env_args(p, n=300)
    p.add_argument("--workers", type=int, default=1)
    p.set_defaults(func=cmd_stats)


def _env_args(p: argparse.ArgumentParser, n: int) -> None:
    p.add_argument("--env", required=True, help="shipped environment name (see `fleet sim list`) or a JSON file")
    p.add_argument("--n", type=int, default=n, help=f"number of frames (default {n})")
    p.add_argument("--seed", type=int, default=0, help="set seed (default 0)")


def _load(args) -> object | None:
    if args.n < 0 or args.seed < 0:
        print("error: --n and --seed must be non-negative", file=sys.stderr)
        return None
    try:
        return load_environment(args.env)
    except EnvironmentSpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return None


def _with_environment(cmd):
    """``cmd(args, env)`` -> ``run(args)``: loads ``--env`` first; exit code 2 if it cannot."""

    @functools.wraps(cmd)
    def run(args) -> int:
        env = _load(args)
        return 2 if env is None else cmd(args, env)

    return run


def cmd_list(args) -> int:
    for name in list_environments():
        kind = "general" if name in GENERAL_SEGMENTS else "target" if name in TARGET_ENVIRONMENTS else "other"
        print(f"{name:22s} {kind:8s} {load_environment(name).description}")
    return 0


@_with_environment
def cmd_render(args, env) -> int:
    from fleet.sim.dataset import render_samples
    from perception_common.samples import write_coco

    samples = render_samples(env, args.n, args.seed, workers=args.workers)
    path = write_coco(samples, args.out, ext=".jpg" if args.jpeg else ".png")
    print(f"wrote {len(samples)} frames, {sum(len(s.boxes) for s in samples)} doors -> {path}")
    return 0


def draw_boxes(sample) -> object:
    """Copy of the image with GT boxes: green closed, red open, thin when difficult."""
    import cv2

    img = sample.image.copy()
    for box, label, diff in zip(sample.boxes, sample.labels, sample.difficult):
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (0, 200, 0) if label == 0 else (0, 0, 255), 1 if diff else 2)
    return img


@_with_environment
def cmd_preview(args, env) -> int:
    import cv2
    import numpy as np

    from fleet.sim.dataset import render_samples

    samples = render_samples(env, max(1, args.n), args.seed)
    tiles = [draw_boxes(s) for s in samples]
    cols = max(1, min(args.cols, len(tiles)))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    sheet = np.vstack([np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)])
    if not cv2.imwrite(args.out, sheet):
        print(f"error: could not write {args.out} (use a .png path)", file=sys.stderr)
        return 1
    print(f"wrote {args.out} ({len(samples)} frames of {env.name})")
    return 0


@_with_environment
def cmd_stats(args, env) -> int:
    from fleet.sim.dataset import render_samples
    from fleet.sim.stats import format_stats, set_stats

    print(format_stats(env.name, set_stats(render_samples(env, args.n, args.seed, workers=args.workers))))
    return 0
