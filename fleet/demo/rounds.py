"""The demo's later rounds (`fleet demo --rounds 2`): from a robot's recording to its next upload,
and the gain of each round.

Between two rounds each robot has run with its champion and recorded its operation
(``fleet agent --record DIR``, perception_common/recording.py). ``label_round`` then does what a
person with a labelling tool does (docs/labelling.md), with the simulator's truth as the person:
choose the frames (fleet/labelling/selection.py), export them with the robot's detections as
pre-labels (COCO), correct the pre-labels (fleet/labelling/sim_labeller.py writes the true
boxes into the exported file), import the corrected file back and write the next upload. The
upload holds the new frames only: the worker trains the next job on the union of the robot's
uploads (its dataset lineage, fleet/services/lineage.py).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet.labelling.export import export_task
from fleet.labelling.importing import read_labelled
from fleet.labelling.selection import SELECTION_FILE, SelectionConfig, read_selection, select_recording
from fleet.labelling.sim_labeller import SimLabeller
from perception_common.boxes import pairwise_iou
from perception_common.recording import read_recording
from perception_common.samples import coco_document, write_coco

__all__ = ["RoundPlan", "corrections", "label_round", "round_gains"]


@dataclass(frozen=True)
class RoundPlan:
    """What one robot's next round uploads: ``n`` frames chosen by ``strategy`` from its
    recording of ``env``."""
    env: str
    n: int
    strategy: str


def corrections(prelabels: np.ndarray, boxes: np.ndarray, labels: np.ndarray, iou: float = 0.5) -> int:
    """How many boxes a person changes to get from the pre-labels [M, 6] to the truth: true doors
    no pre-label of the right class covers, plus pre-labels that cover no true door."""
    if not len(prelabels) or not len(boxes):
        return len(prelabels) + len(boxes)
    hit = (pairwise_iou(prelabels[:, :4], boxes) >= iou) & (prelabels[:, 5:6].astype(np.int64) == labels[None, :])
    return int((~hit.any(0)).sum() + (~hit.any(1)).sum())


def label_round(recording: Path, work: Path, plan: RoundPlan) -> dict:
    """Select, export, label (simulated), import and write the upload folder ``work``/upload
    -> what was done (counts, the selection's scores, the upload folder)."""
    doc = select_recording(recording, SelectionConfig(n=plan.n, strategy=plan.strategy))
    frames = read_selection(recording / SELECTION_FILE, read_recording(recording))
    task = export_task(frames, "coco", work / "task")
    truth = SimLabeller().label_all(frames)
    changed = sum(corrections(f.detections, s.boxes, s.labels) for f, s in zip(frames, truth))
    # the person's corrections, saved into the exported file as a labelling tool would
    task.write_text(json.dumps(coco_document(truth, [f"images/{f.image_path.name}" for f in frames])))
    labelled, _ = read_labelled(task, "coco", work / "task" / "images")
    upload = labelled
    write_coco(upload, work / "upload")
    return {"recorded": doc["pool"], "selected": len(frames), "strategy": plan.strategy,
            "mean_score": round(float(np.mean([r["score"] for r in doc["selected"]])), 3) if frames else 0.0,
            "prelabels": int(sum(len(f.detections) for f in frames)), "true_doors": int(sum(len(s.boxes) for s in labelled)),
            "corrections": changed, "uploaded": len(upload), "upload": str(work / "upload")}


def round_gains(rounds: list[dict]) -> list[dict]:
    """Per robot and round: the version it runs, TP@BFD and full-curve mAP of what it runs on
    its unseen frames, and the gain over the round before."""
    out = []
    prev: dict[str, dict] = {}
    for rd in rounds:
        for r in rd["robots"]:
            d = r.get("adapted") or {}
            row = {"round": rd["round"], "robot_id": r["robot_id"], "version": r.get("adapter_version"),
                   "runs": r.get("runs"), "gate": r.get("gate"), "tp_at_bfd": d.get("tp_at_bfd"),
                   "map_full": d.get("map_full"), "labelling": rd.get("labelling", {}).get(r["robot_id"])}
            before = prev.get(r["robot_id"])
            for k in ("tp_at_bfd", "map_full"):
                ok = before is not None and row[k] is not None and before[k] is not None
                row[f"gain_{k}"] = round(row[k] - before[k], 3) if ok else None
            prev[r["robot_id"]] = row
            out.append(row)
    return out
