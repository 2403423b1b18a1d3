"""Which recorded frames are worth a person's time (`fleet samples select`).

A recording (perception_common/recording.py) holds, per frame, the TaskNet's raw proposals and
the detections the robot published (its adapter's, or its recalibrated TaskNet's). Strategies:

- ``uncertainty``: where the TaskNet and the published detector disagree, and where detections
  sit near an operating threshold. Per frame, each of these counts one (``FrameUncertainty``):
  a TaskNet detection (NMS, confidence >= ``tasknet_threshold``) that no published box matches
  (IoU >= ``match_iou``), a published box no TaskNet detection matches, a matched pair whose
  labels differ (a label flip); and each box near a threshold adds up to one, by a triangle of
  half-width ``band`` around it (the TaskNet's boxes around ``tasknet_threshold``, the published
  ones around ``adapter_threshold``). The score is the sum: the frames where a label is most
  likely to change what the adapter learns come first.
- ``diverse``: k-centre greedy on image embeddings (the core-set approach of Sener & Savarese,
  docs/references.md; the embedding: fleet/labelling/embeddings.py): each next frame is the one
  farthest from every frame chosen so far, starting from the frame nearest the mean.
- ``random``: a seeded uniform draw (the baseline the experiment compares against).
- ``uncertainty+diverse``: the ``pool_factor * n`` most uncertain frames, then k-centre within
  them starting from the most uncertain: uncertain frames that are not all alike.

The selection and every frame's scores are written beside the frames (``selection.json``).
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fleet.labelling.embeddings import image_embedding
from fleet.labelling.errors import LabellingError
from perception_common.boxes import cxcywh_norm_to_xyxy, nms, pairwise_iou
from perception_common.config import check_types, require, setting
from perception_common.recording import FRAMES_DIR, RecordedFrame, RecordingError, frame_stem, read_recording

__all__ = ["STRATEGIES", "SELECTION_FILE", "SelectionConfig", "FrameUncertainty", "frame_uncertainty",
           "k_centre_greedy", "select_indices", "select_recording", "read_selection"]

STRATEGIES = ("uncertainty", "diverse", "random", "uncertainty+diverse")
SELECTION_FILE = "selection.json"


@dataclass
class SelectionConfig:
    n: int = setting(60, "frames to select")
    strategy: str = setting("uncertainty", "uncertainty | diverse | random | uncertainty+diverse", choices=STRATEGIES)
    seed: int = setting(0, "seed of the random strategy")
    tasknet_threshold: float = setting(0.75, "the TaskNet's operating threshold (its detections for the disagreement)")
    adapter_threshold: float = setting(0.5, "the published detector's operating threshold")
    band: float = setting(0.15, "a box whose score lies within this of its threshold counts as near it")
    match_iou: float = setting(0.5, "a TaskNet box and a published box overlapping this much are the same door")
    nms_iou: float = setting(0.5, "NMS of the TaskNet's proposals")
    pool_factor: float = setting(3.0, "uncertainty+diverse: k-centre within the pool_factor * n most uncertain frames")
    out: str = setting("", 'the selection file ("": selection.json in the recording folder)')

    def __post_init__(self) -> None:
        check_types(self)
        require(self, "n", self.n >= 1, "must be >= 1")
        for name in ("tasknet_threshold", "adapter_threshold", "match_iou", "nms_iou"):
            require(self, name, 0.0 <= getattr(self, name) <= 1.0, "must lie in [0, 1]")
        require(self, "band", 0.0 < self.band <= 1.0, "must lie in (0, 1]")
        require(self, "pool_factor", self.pool_factor >= 1.0, "must be >= 1")


@dataclass(frozen=True)
class FrameUncertainty:
    unmatched_tasknet: int  # TaskNet detections the published detector does not have
    unmatched_published: int  # published boxes the TaskNet does not detect
    label_flips: int  # the same door, another class
    near_threshold: float  # sum over boxes of the triangle around each one's threshold

    @property
    def score(self) -> float:
        return float(self.unmatched_tasknet + self.unmatched_published + self.label_flips + self.near_threshold)


def _near(scores: np.ndarray, threshold: float, band: float) -> float:
    return float(np.clip(1.0 - np.abs(scores - threshold) / band, 0.0, None).sum())


def _tasknet_boxes(proposals: np.ndarray, width: int, height: int, cfg: SelectionConfig):
    p = np.asarray(proposals, np.float32).reshape(-1, 7)
    boxes = cxcywh_norm_to_xyxy(p[:, :4], width, height)
    keep = nms(boxes, p[:, 4], cfg.nms_iou)
    return boxes[keep], p[keep, 4], np.argmax(p[keep, 5:7], axis=1)


def _greedy_matches(a: np.ndarray, b: np.ndarray, min_iou: float) -> list[tuple[int, int]]:
    """Pairs (i in a, j in b), highest IoU first, each box used once."""
    if not len(a) or not len(b):
        return []
    iou = pairwise_iou(a, b)
    pairs = sorted(((iou[i, j], i, j) for i, j in zip(*np.nonzero(iou >= min_iou))), key=lambda t: (-t[0], t[1], t[2]))
    used_a: set[int] = set()
    used_b: set[int] = set()
    out = []
    for _, i, j in pairs:
        if i not in used_a and j not in used_b:
            used_a.add(int(i))
            used_b.add(int(j))
            out.append((int(i), int(j)))
    return out


def frame_uncertainty(proposals: np.ndarray, detections: np.ndarray, width: int, height: int, cfg: SelectionConfig,
                      published_threshold: float | None = None) -> FrameUncertainty:
    """One frame's disagreement and near-threshold counts (``published_threshold``: the
    published detector's threshold when it is not ``cfg.adapter_threshold``)."""
    t_boxes, t_scores, t_labels = _tasknet_boxes(proposals, width, height, cfg)
    d = np.asarray(detections, np.float32).reshape(-1, 6)
    on = t_scores >= cfg.tasknet_threshold
    matches = _greedy_matches(t_boxes[on], d[:, :4], cfg.match_iou)
    flips = sum(1 for i, j in matches if int(t_labels[on][i]) != int(d[j, 5]))
    thr = cfg.adapter_threshold if published_threshold is None else published_threshold
    return FrameUncertainty(int(on.sum()) - len(matches), len(d) - len(matches), flips,
                            round(_near(t_scores, cfg.tasknet_threshold, cfg.band) + _near(d[:, 4], thr, cfg.band), 6))


def k_centre_greedy(embeddings: np.ndarray, n: int, candidates: Sequence[int] | None = None,
                    first: int | None = None) -> tuple[list[int], list[float]]:
    """Farthest-first traversal over ``candidates`` (default: every row) -> (chosen indices in
    order, each one's distance to the frames chosen before it; inf for the first). ``first``
    (default: the candidate nearest the candidates' mean) starts it."""
    emb = np.asarray(embeddings, np.float64)
    cand = np.arange(len(emb)) if candidates is None else np.asarray(list(candidates), np.int64)
    n = min(n, len(cand))
    if n <= 0:
        return [], []
    x = emb[cand]
    start = int(np.argmin(np.linalg.norm(x - x.mean(0), axis=1))) if first is None else int(np.flatnonzero(cand == first)[0])
    chosen, gaps = [start], [math.inf]
    dist = np.linalg.norm(x - x[start], axis=1)
    dist[start] = -np.inf
    while len(chosen) < n:
        i = int(np.argmax(dist))  # ties: the lowest index
        chosen.append(i)
        gaps.append(float(dist[i]))
        dist = np.minimum(dist, np.linalg.norm(x - x[i], axis=1))
        dist[chosen] = -np.inf
    return [int(cand[i]) for i in chosen], gaps


def select_indices(strategy: str, n: int, scores: np.ndarray, embeddings: np.ndarray | None = None, seed: int = 0,
                   pool_factor: float = 3.0) -> tuple[list[int], dict[int, float]]:
    """-> (the chosen frames' indices, best first; {index: k-centre distance} where k-centre chose)."""
    scores = np.asarray(scores, np.float64)
    n = min(n, len(scores))
    by_score = [int(i) for i in np.argsort(-scores, kind="stable")]
    if strategy == "uncertainty":
        return by_score[:n], {}
    if strategy == "random":
        return [int(i) for i in np.random.default_rng(seed).permutation(len(scores))[:n]], {}
    if embeddings is None:
        raise ValueError(f"strategy {strategy} needs the frames' embeddings")
    if strategy == "diverse":
        chosen, gaps = k_centre_greedy(embeddings, n)
    elif strategy == "uncertainty+diverse":
        pool = by_score[:max(n, math.ceil(pool_factor * n))]
        chosen, gaps = k_centre_greedy(embeddings, n, pool, first=pool[0])
    else:
        raise ValueError(f"unknown strategy {strategy!r}; known: {', '.join(STRATEGIES)}")
    return chosen, dict(zip(chosen, gaps))


def _frame_scores(frames: list[RecordedFrame], cfg: SelectionConfig) -> tuple[list[FrameUncertainty], list[np.ndarray] | None]:
    """Every frame's uncertainty and, where the strategy needs them, the images' embeddings."""
    needs_images = cfg.strategy in ("diverse", "uncertainty+diverse")
    out, emb = [], []
    for f in frames:
        try:
            image = f.load_image()
        except RecordingError as e:
            raise LabellingError("bad_recording", str(e)) from None
        h, w = image.shape[:2]
        published = cfg.tasknet_threshold if f.mode == "tasknet" else None
        out.append(frame_uncertainty(f.proposals, f.detections, w, h, cfg, published))
        if needs_images:
            emb.append(image_embedding(image))
    return out, (emb if needs_images else None)


def select_recording(folder: str | Path, cfg: SelectionConfig) -> dict:
    """Choose ``cfg.n`` frames of the recording in ``folder`` -> the selection document, also
    written to ``cfg.out`` (default ``folder``/selection.json)."""
    folder = Path(folder)
    try:
        frames = read_recording(folder)
    except RecordingError as e:
        raise LabellingError("bad_recording", str(e)) from None
    unc, emb = _frame_scores(frames, cfg)
    scores = np.array([u.score for u in unc])
    chosen, gaps = select_indices(cfg.strategy, cfg.n, scores, None if emb is None else np.stack(emb), cfg.seed,
                                  cfg.pool_factor)
    row = lambda i: {"seq": frames[i].seq, "image": f"{FRAMES_DIR}/{frames[i].image_path.name}",  # noqa: E731
                     "source_id": frames[i].source_id, "mode": frames[i].mode, "score": round(unc[i].score, 6),
                     **asdict(unc[i])}
    doc = {"strategy": cfg.strategy, "n": len(chosen), "pool": len(frames), "config": asdict(cfg),
           "selected": [{"rank": r, **row(i), **({"kcentre_distance": _finite(gaps[i])} if i in gaps else {})}
                        for r, i in enumerate(chosen)],
           "scores": [row(i) for i in range(len(frames))]}
    path = Path(cfg.out) if cfg.out else folder / SELECTION_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
    return doc


def _finite(v: float) -> float | None:
    return None if not math.isfinite(v) else round(v, 6)


def read_selection(path: str | Path, frames: list[RecordedFrame]) -> list[RecordedFrame]:
    """The frames a selection file names, in its order; LabellingError("bad_selection") if the
    file is malformed or names a frame the recording lacks."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise LabellingError("bad_selection", f"{path.name}: not readable JSON ({type(e).__name__})") from None
    rows = doc.get("selected") if isinstance(doc, dict) else None
    if not isinstance(rows, list):
        raise LabellingError("bad_selection", f"{path.name}: no 'selected' list")
    by_seq = {f.seq: f for f in frames}
    out = []
    for i, r in enumerate(rows):
        seq = r.get("seq") if isinstance(r, dict) else None
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise LabellingError("bad_selection", f"{path.name}: selected[{i}].seq must be an integer")
        if seq not in by_seq:
            raise LabellingError("bad_selection", f"{path.name}: selected[{i}].seq {seq} ({frame_stem(seq) if 0 <= seq < 10**10 else seq}) "
                                 "is not a frame of the recording")
        out.append(by_seq[seq])
    return out
