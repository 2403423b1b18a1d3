"""The diagnosis table of this folder's README, from its yardstick.json: per environment and on
the mean, class accuracy on found doors, door AP and TP@BFD of the recalibrated TaskNet, the
shipped adapter, the TaskNet fine-tuned on the pool and the ceiling (pool + 2,000 frames); the
adapter's door AP against the recalibrated TaskNet's with its paired interval; what the
fine-tunes trained (steps, epochs, CPU-seconds).

    .venv/bin/python docs/experiments/yardstick_ceiling/diagnosis.py [docs/experiments/yardstick_ceiling/yardstick.json]
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

METHODS = ("recalibrated", "anchored_image", "full_ft_dual", "ceiling_ft", "ceiling_ft_dual")
METRICS = (("class_accuracy", "class accuracy on found doors, %"), ("door_ap", "door AP (class-agnostic)"),
           ("tp_at_bfd", "TP@BFD"))


def _f(v, sign: str = "") -> str:
    return "-" if not isinstance(v, (int, float)) or not math.isfinite(v) else f"{v:{sign}.2f}"


def _ci(row: dict, key: str) -> str:
    return f"{_f(row.get(key), '+')} [{_f(row.get(key + '_lo'), '+')}, {_f(row.get(key + '_hi'), '+')}]" if key in row else "-"


def tables(doc: dict) -> list[str]:
    envs = list(doc["mean_over"])
    others = [e for e in doc["environments"] if e not in envs and all(m in doc["environments"][e] for m in METHODS)]
    cols = envs + ["mean"] + others
    row_of = lambda e, m: doc["mean"].get(m, {}) if e == "mean" else doc["environments"][e].get(m, {})  # noqa: E731
    lines = []
    for key, title in METRICS:
        lines += [f"{title}:", "", "| method | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        lines += [f"| {m} | " + " | ".join(_f(row_of(e, m).get(key)) for e in cols) + " |" for m in METHODS]
        lines.append("")
    lines += ["Door AP, the adapter minus the recalibrated TaskNet, paired 95 % interval "
              "(the mean: each environment resampled on its own):", "",
              "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
              "| " + " | ".join(_ci(row_of(e, "anchored_image"), "vs_recal_door_ap") for e in cols) + " |", ""]
    lines += ["What the fine-tunes trained (wall / CPU seconds of the optimisation, steps, epochs over their frames):", "",
              "| environment | method | frames | steps | epochs | train s | train CPU-s |", "|---|---|---|---|---|---|---|"]
    for e in doc["environments"]:
        for m in ("full_ft_dual", "ceiling_ft"):
            t = doc["environments"][e].get(m, {}).get("train")
            if t:
                lines.append(f"| {e} | {m} | {t['n_train']:.0f} | {t['steps']:.0f} | {t['epochs']:.2f} | {t['train_seconds']:.0f} | "
                             f"{t['train_cpu_seconds']:.0f} |")
    return lines


if __name__ == "__main__":
    path = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).with_name("yardstick.json"))
    print("\n".join(tables(json.loads(path.read_text()))))
