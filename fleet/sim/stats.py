"""Summary statistics of a rendered set (``fleet sim stats``): doors, open ratio, box sizes."""
from __future__ import annotations

import numpy as np

from perception_common.samples import Sample

__all__ = ["set_stats", "format_stats"]


def set_stats(samples: list[Sample]) -> dict:
    """Counts and box size percentiles of ``samples`` (JSON-serialisable dict)."""
    boxes = np.concatenate([s.boxes for s in samples]) if samples else np.zeros((0, 4), np.float32)
    labels = np.concatenate([s.labels for s in samples]) if samples else np.zeros(0, np.int64)
    diff = np.concatenate([s.difficult for s in samples]) if samples else np.zeros(0, bool)
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    pct = lambda v: {f"p{q}": round(float(np.percentile(v, q)), 1) for q in (5, 25, 50, 75, 95)} if len(v) else {}  # noqa: E731
    per_frame = np.bincount([len(s.boxes) for s in samples], minlength=5) if samples else np.zeros(5, int)
    layouts = [s.meta.get("layout", "?") for s in samples]
    distractors = sum(len(s.meta.get("distractors", [])) for s in samples)
    return {
        "frames": len(samples),
        "doors": int(len(labels)),
        "doors_per_frame": round(len(labels) / max(1, len(samples)), 2),
        "frames_by_door_count": per_frame.tolist(),
        "open_ratio": round(float(labels.mean()), 3) if len(labels) else 0.0,
        "difficult_ratio": round(float(diff.mean()), 3) if len(diff) else 0.0,
        "corridor_ratio": round(layouts.count("corridor") / max(1, len(layouts)), 3),
        "distractors_per_frame": round(distractors / max(1, len(samples)), 2),
        "box_width": pct(w),
        "box_height": pct(h),
        "height_over_width": pct(h / np.maximum(w, 1e-3)),
        "mean_brightness": round(float(np.mean([s.image.mean() for s in samples])), 1) if samples else 0.0,
    }


def format_stats(name: str, st: dict) -> str:
    lines = [f"environment {name}: {st['frames']} frames, {st['doors']} doors ({st['doors_per_frame']} per frame)"]
    lines.append(f"  frames with 0..n doors: {st['frames_by_door_count']}")
    lines.append(f"  open ratio {st['open_ratio']:.3f}, difficult {st['difficult_ratio']:.3f}, corridors {st['corridor_ratio']:.3f}, "
                 f"distractors/frame {st['distractors_per_frame']}, mean brightness {st['mean_brightness']}")
    for key in ("box_width", "box_height", "height_over_width"):
        v = st[key]
        lines.append(f"  {key:18s} " + "  ".join(f"{k} {x}" for k, x in v.items()))
    return "\n".join(lines)
