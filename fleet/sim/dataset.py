"""Sets of simulated frames: seeding, parallel rendering, an on-disk cache, the general domain.

Frame ``i`` of a set rendered with ``seed`` uses the frame seed ``frame_seed(seed, i)`` (a
``numpy.random.SeedSequence`` of (seed, i)), so a set is the same whatever the worker count.
Parallel rendering uses a multiprocessing Pool with the 'spawn' start method (safe beside Zenoh
sessions and torch threads).

Cache: one ``.npz`` per set, named by the environment's fingerprint (hash of its JSON), the
renderer version, n and seed; written to a temporary file and renamed, so a cache file is
always complete. Directory: ``cache_dir``, else $FLEET_SIM_CACHE, else ~/.cache/door_fleet/sim.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import tempfile
from pathlib import Path

import numpy as np

from fleet.sim.environment import GENERAL_SEGMENTS, Environment, load_environment
from perception_common.runtime.child_processes import die_with_parent
from perception_common.samples import Sample

__all__ = ["frame_seed", "render_samples", "default_cache_dir", "cache_path", "save_samples",
           "load_samples", "load_or_render", "general_samples"]


def frame_seed(seed: int, i: int) -> int:
    """Seed of frame ``i`` of a set rendered with ``seed`` (63-bit, deterministic)."""
    if seed < 0 or i < 0:
        raise ValueError(f"seed and frame index must be non-negative, got {seed}, {i}")
    return int(np.random.SeedSequence([int(seed), int(i)]).generate_state(2, np.uint32).astype(np.uint64) @ np.array([1 << 31, 1], np.uint64))


def _render_chunk(args: tuple[dict, int, list[int]]) -> list[Sample]:
    env_dict, seed, indices = args
    import cv2

    from fleet.sim.render import render_frame

    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would oversubscribe
    env = Environment.from_dict(env_dict)
    out = []
    for i in indices:
        s = render_frame(env, frame_seed(seed, i))
        s.image_id = f"{env.name}_s{seed}_{i:06d}"
        s.meta["index"] = i
        out.append(s)
    return out


def render_samples(env: Environment | str, n: int, seed: int, workers: int = 1) -> list[Sample]:
    """``n`` frames of ``env`` (an Environment, a shipped name or a JSON path); frame i uses
    ``frame_seed(seed, i)``. ``workers`` > 1 renders in a 'spawn' Pool; the result is identical."""
    env = load_environment(env)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if workers <= 1 or n < 8:
        return _render_chunk((env.to_dict(), seed, list(range(n))))
    chunk = max(1, min(64, n // (workers * 4)))
    jobs = [(env.to_dict(), seed, list(range(a, min(n, a + chunk)))) for a in range(0, n, chunk)]
    # the workers go with this process if it is killed (perception_common/runtime/child_processes.py);
    # the pool lives within this call, so the thread that forks them outlives them
    with mp.get_context("spawn").Pool(workers, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
        parts = pool.map(_render_chunk, jobs)
    return [s for part in parts for s in part]


# ------------------------------------------------------------------------------ cache
def default_cache_dir() -> Path:
    return Path(os.environ.get("FLEET_SIM_CACHE") or Path.home() / ".cache" / "door_fleet" / "sim")


def cache_path(env: Environment, n: int, seed: int, cache_dir: str | Path | None = None) -> Path:
    from fleet.sim.render import RENDER_VERSION

    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return root / f"{env.name}_{env.fingerprint()}_r{RENDER_VERSION}_n{n}_s{seed}.npz"


def save_samples(samples: list[Sample], path: str | Path) -> Path:
    """All samples of a set in one .npz (written atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    counts = np.array([len(s.boxes) for s in samples], np.int64)
    images = np.stack([s.image for s in samples]) if samples else np.zeros((0, 240, 320, 3), np.uint8)
    arrays = {
        "images": images,
        "counts": counts,
        "boxes": np.concatenate([s.boxes for s in samples]) if samples else np.zeros((0, 4), np.float32),
        "labels": np.concatenate([s.labels for s in samples]) if samples else np.zeros(0, np.int64),
        "difficult": np.concatenate([s.difficult for s in samples]) if samples else np.zeros(0, bool),
        "ids": np.array(json.dumps([s.image_id for s in samples])),
        "meta": np.array(json.dumps([s.meta for s in samples])),
    }
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_samples(path: str | Path) -> list[Sample]:
    with np.load(path, allow_pickle=False) as z:
        images, counts = z["images"], z["counts"]
        boxes, labels, diff = z["boxes"], z["labels"], z["difficult"]
        ids, metas = json.loads(str(z["ids"])), json.loads(str(z["meta"]))
    out, k = [], 0
    for i in range(len(images)):
        c = int(counts[i])
        out.append(Sample(images[i], boxes[k:k + c], labels[k:k + c], ids[i], diff[k:k + c], metas[i]))
        k += c
    return out


def load_or_render(env: Environment | str, n: int, seed: int, cache_dir: str | Path | None = None, workers: int = 1) -> list[Sample]:
    """``render_samples`` through the on-disk cache (a corrupt cache file is re-rendered)."""
    env = load_environment(env)
    path = cache_path(env, n, seed, cache_dir)
    if path.exists():
        try:
            samples = load_samples(path)
            if len(samples) == n:
                return samples
        except (OSError, ValueError, KeyError):
            pass  # unreadable or truncated: render again and overwrite
    samples = render_samples(env, n, seed, workers)
    save_samples(samples, path)
    return samples


def general_samples(n_per_segment: int, seed: int, cache_dir: str | Path | None = None, workers: int = 1,
                    segments: tuple[str, ...] = GENERAL_SEGMENTS) -> list[Sample]:
    """The general domain: ``n_per_segment`` frames of each segment, ``meta['segment']`` set.
    Each segment's environment has its own ``seed`` field, so segments never share frames."""
    out = []
    for name in segments:
        for s in load_or_render(name, n_per_segment, seed, cache_dir, workers):
            s.meta["segment"] = name
            out.append(s)
    return out
