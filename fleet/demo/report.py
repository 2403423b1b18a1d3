"""The demo's HTML report: a results table of the three detectors per robot (TaskNet at 0.75,
recalibrated TaskNet, adapter: TP@BFD and full-curve mAP with their intervals, TP / FP / BFD at
each one's operating point), which one each robot runs and why, per-robot charts (the operating
curve: TP against BFD for the three; the operating-point bars) and example frames with
TaskNet+NMS boxes next to the adapter's (like the R2SNet paper's Fig. 2). Plain HTML with PNG images
beside it; no network resources. With more than one round (``fleet demo --rounds 2``), a table of
each robot's rounds: what it ran, its TP@BFD and full-curve mAP on the same unseen frames and the
gain over the round before, and what the round's labelling did (frames selected, pre-labels
corrected, frames uploaded).

Imports: cv2 and matplotlib load inside the functions that draw, only when a report is written.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from perception_common import CLASS_NAMES

__all__ = ["draw_boxes", "side_by_side", "robot_chart", "curve_chart", "fleet_chart", "rounds_table", "write_report"]

_SERIES = (("tasknet", "TaskNet @0.75", "#bbbbbb"), ("recalibrated", "recalibrated TaskNet", "#777777"),
           ("adapted", "adapted", "#2b7bba"))
# BGR colours: closed doors red-ish, open doors green, ground truth thin white.
_COLORS = {0: (60, 60, 230), 1: (60, 200, 60)}


def draw_boxes(image: np.ndarray, rows: list, truth: list | None = None, title: str = "") -> np.ndarray:
    """``rows``: [x0, y0, x1, y1, score, label]; ``truth``: [x0, y0, x1, y1, label]."""
    import cv2

    img = image.copy()
    for t in truth or []:
        x0, y0, x1, y1 = (int(round(v)) for v in t[:4])
        cv2.rectangle(img, (x0, y0), (x1, y1), (255, 255, 255), 1, cv2.LINE_AA)
    for r in rows:
        x0, y0, x1, y1 = (int(round(v)) for v in r[:4])
        color = _COLORS.get(int(r[5]), (200, 200, 0))
        cv2.rectangle(img, (x0, y0), (x1, y1), color, 2, cv2.LINE_AA)
        cv2.putText(img, f"{CLASS_NAMES[int(r[5])]} {r[4]:.2f}", (x0 + 2, max(10, y0 - 3)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, color, 1, cv2.LINE_AA)
    if title:
        cv2.rectangle(img, (0, 0), (img.shape[1], 14), (0, 0, 0), -1)
        cv2.putText(img, title, (3, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def side_by_side(example: dict) -> np.ndarray:
    import cv2

    image = cv2.imread(example["image"], cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(example["image"])
    left = draw_boxes(image, example.get("tasknet", []), example.get("truth"), "TaskNet + NMS")
    right = draw_boxes(image, example.get("adapted", []), example.get("truth"),
                       f"TaskNet + adapter v{example.get('adapter_version')} + NMS")
    gap = np.full((image.shape[0], 6, 3), 255, np.uint8)
    return np.concatenate([left, gap, right], axis=1)


def _pyplot():
    """matplotlib.pyplot on the Agg backend (no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _saved(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def robot_chart(robot: dict, path: Path) -> Path | None:
    plt = _pyplot()

    if not robot.get("tasknet"):
        return None
    names = ["map_full", "tp", "fp", "bfd"]
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(4.6, 2.6), dpi=100)
    for j, (key, label, color) in enumerate(_SERIES):
        d = robot.get(key)
        if d:
            ax.bar(x + (j - 1) * 0.27, [d.get(n) or 0 for n in names], 0.27, label=label, color=color)
    ax.set_xticks(x, ["full mAP", "TP %", "FP %", "BFD %"])
    ax.set_title(f"{robot['robot_id']} ({robot.get('environment')})", fontsize=9)
    ax.legend(fontsize=7)
    ax.tick_params(labelsize=8)
    return _saved(plt, fig, path)


def curve_chart(robot: dict, path: Path) -> Path | None:
    """The operating curve of each detector on the robot's unseen frames: the best TP rate
    (right class) reached with BFD <= x, both in % of ground-truth doors."""
    series = [(key, label, color, (robot.get(key) or {}).get("curve")) for key, label, color in _SERIES]
    series = [s for s in series if s[3] and s[3].get("bfd")]
    if not series:
        return None
    plt = _pyplot()

    fig, ax = plt.subplots(figsize=(4.6, 2.8), dpi=100)
    for key, label, color, curve in series:
        tp_at_bfd = (robot.get(key) or {}).get("tp_at_bfd")
        text = label if tp_at_bfd is None else f"{label} (TP@BFD {tp_at_bfd:.1f})"
        ax.step(curve["bfd"], curve["tp"], where="post", label=text, color=color, linewidth=2 if key == "adapted" else 1.3)
    ax.axvspan(0.5, 8.0, color="#2b7bba", alpha=0.06, lw=0)  # the budgets TP@BFD averages over
    ax.set_xscale("symlog", linthresh=1.0)
    ticks = [b for b in (0, 0.5, 1, 2, 4, 8, 16, 32) if b <= max(max(c["bfd"]) for *_, c in series)]
    ax.set_xticks(ticks, [f"{b:g}" for b in ticks])
    ax.set_xlabel("BFD (phantom doors), % of doors", fontsize=8)
    ax.set_ylabel("TP (right class), % of doors", fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_title(f"{robot['robot_id']}: operating curve", fontsize=9)
    ax.legend(fontsize=6.5, loc="upper left")
    ax.tick_params(labelsize=7)
    return _saved(plt, fig, path)


def fleet_chart(results: dict, path: Path) -> Path | None:
    plt = _pyplot()

    robots = [r for r in results["robots"] if r.get("tasknet")]
    if not robots:
        return None
    x = np.arange(len(robots))
    fig, ax = plt.subplots(figsize=(1.6 * len(robots) + 2, 2.8), dpi=100)
    for j, (key, label, color) in enumerate(_SERIES):
        ax.bar(x + (j - 1) * 0.27, [(r.get(key) or {}).get("map_full") or 0 for r in robots], 0.27, label=label, color=color)
    ax.set_xticks(x, [f"{r['robot_id']}\n{r.get('environment')}" for r in robots], fontsize=7)
    ax.set_ylabel("full-curve mAP (unseen frames)", fontsize=8)
    ax.legend(fontsize=7)
    return _saved(plt, fig, path)


def _fmt(d: dict | None, k: str) -> str:
    return "-" if not d or d.get(k) is None else f"{d[k]:.1f}"


def _ci(d: dict | None, key: str = "map_full") -> str:
    if not d or d.get(key) is None:
        return "-"
    return f"{d[key]:.1f} [{_fmt(d, key + '_lo')}, {_fmt(d, key + '_hi')}]"


def _gain(v) -> str:
    return "" if v is None else f" ({v:+.1f})"


def rounds_table(gains: list[dict]) -> str:
    """The HTML table of every robot's rounds (fleet/demo/rounds.py ``round_gains``)."""
    if not gains:
        return ""
    rows = ["<h2>Rounds</h2><p>Each round on the same unseen frames: the detector each robot runs after it "
            "(a later round's version runs only when the gate promoted it), TP@BFD and full-curve mAP with the gain "
            "over the round before; a later round's frames were selected from the robot's recorded operation and "
            "labelled by the simulated labeller (the simulator's truth correcting the robot's pre-labels).</p>",
            "<table><tr><th>robot</th><th>round</th><th>version</th><th>runs</th><th>gate</th><th>TP@BFD (gain)</th>"
            "<th>full mAP (gain)</th><th>recorded</th><th>selected</th><th>boxes changed (pre-labels / true doors)</th>"
            "<th>uploaded</th></tr>"]
    for g in sorted(gains, key=lambda g: (g["robot_id"], g["round"])):
        lab = g.get("labelling") or {}
        rows.append(f"<tr><td>{html.escape(g['robot_id'])}</td><td>{g['round']}</td><td>{g.get('version') or '-'}</td>"
                    f"<td>{html.escape(str(g.get('runs') or '-'))}</td><td>{html.escape(str(g.get('gate') or '-'))}</td>"
                    f"<td>{_fmt(g, 'tp_at_bfd')}{_gain(g.get('gain_tp_at_bfd'))}</td>"
                    f"<td>{_fmt(g, 'map_full')}{_gain(g.get('gain_map_full'))}</td>"
                    + "".join(f"<td>{lab.get(k, '-')}</td>" for k in ("recorded", "selected"))
                    + f"<td>{lab.get('corrections', '-')} ({lab.get('prelabels', '-')} / {lab.get('true_doors', '-')})</td>"
                    f"<td>{lab.get('uploaded', '-')}</td></tr>")
    return "\n".join(rows) + "</table>"


def write_report(results: dict, folder: str | Path) -> Path:
    """Write ``folder/index.html`` (+ PNGs, + results.json). Returns the HTML path."""
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(results, indent=1, default=float))
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>Fleet demo</title>",
             "<style>body{font-family:sans-serif;margin:20px}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}th{background:#eee}"
             "img{margin:4px}</style></head><body>",
             f"<h1>Fleet demo: {len(results['robots'])} robots, {results['wall_s']:.0f} s</h1>",
             "<p>Three detectors on frames each robot never uploaded: the TaskNet at the R2SNet paper's 0.75, the "
             "robot's recalibrated TaskNet and its adapter. TP@BFD, the figure a robot feels at its threshold: "
             "the mean over BFD (phantom doors) budgets of 0.5, 1, 2, 4 and 8 % of ground-truth doors of the best "
             "right-class TP rate reached within the budget. Full-curve mAP: VOC AP@0.5 x100 after NMS. Both with a "
             "bootstrap 95 % interval over the frames; TP / FP / BFD as % of ground-truth doors at each "
             "detector's operating threshold (chosen on the robot's own pool).</p>",
             "<table><tr><th>robot</th><th>environment</th><th>version</th><th>runs</th><th>frames</th>"
             + "".join(f"<th>{label} TP@BFD</th><th>full mAP</th><th>TP</th><th>FP</th><th>BFD</th>" for _, label, _ in _SERIES)
             + "<th>adaptation s</th><th>onboarding to champion s</th></tr>"]
    for r in results["robots"]:
        tm = r.get("timings", {})
        parts.append(
            f"<tr><td>{html.escape(r['robot_id'])}</td><td>{html.escape(str(r.get('environment')))}</td>"
            f"<td>{r.get('adapter_version') or '-'}</td><td>{html.escape(str(r.get('runs') or '-'))}</td>"
            f"<td>{r.get('eval_frames')}</td>"
            + "".join(f"<td>{_ci(r.get(key), 'tp_at_bfd')}</td><td>{_ci(r.get(key))}</td>"
                      + "".join(f"<td>{_fmt(r.get(key), k)}</td>" for k in ("tp", "fp", "bfd")) for key, _, _ in _SERIES)
            + f"<td>{_fmt(tm, 'adaptation_s')}</td><td>{_fmt(tm, 'onboarding_to_champion_s')}</td></tr>")
    parts.append("</table>")
    parts.append(rounds_table(results.get("round_gains", [])))
    chart = fleet_chart(results, folder / "fleet_map.png")
    if chart:
        parts.append(f"<h2>Fleet</h2><img src='{chart.name}'>")
    for r in results["robots"]:
        parts.append(f"<h2>{html.escape(r['robot_id'])} &mdash; {html.escape(str(r.get('environment')))}</h2>")
        if r.get("gate_reason"):
            parts.append(f"<p>runs {html.escape(str(r.get('runs') or '-'))}: {html.escape(str(r['gate_reason']))}</p>")
        if r.get("gate_reasons"):
            parts.append("<ul>" + "".join(f"<li>{html.escape(str(x))}</li>" for x in r["gate_reasons"]) + "</ul>")
        charts = [curve_chart(r, folder / f"{r['robot_id']}_curve.png"), robot_chart(r, folder / f"{r['robot_id']}_chart.png")]
        if any(charts):
            parts.append("".join(f"<img src='{c.name}'>" for c in charts if c) + "<br>")
        for i, ex in enumerate(r.get("examples", [])):
            try:
                img = side_by_side(ex)
            except (FileNotFoundError, KeyError):
                continue
            name = f"{r['robot_id']}_example{i}.png"
            cv2.imwrite(str(folder / name), img)
            parts.append(f"<img src='{name}' title='frame {ex.get('frame')}'>")
    parts.append("<p>White: ground truth. Red: closed door, green: open door (label, confidence).</p></body></html>")
    path = folder / "index.html"
    path.write_text("\n".join(parts))
    return path
