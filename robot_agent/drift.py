"""A drift signal: do the TaskNet's live proposals still look like those of the onboarding pool?

The reference is the proposals the TaskNet gives on the robot's own onboarding pool (the frames
it uploaded), asked by the agent through the same client and ``k`` as its live frames; the
agent keeps it beside its adapter cache, so a restart keeps it (docs/operations.md, "Drift").

Four statistics of each frame's proposals ``[cx, cy, w, h, conf, p_closed, p_open]``, one
value each per frame (a frame's proposals overlap and move together, so the frame, not the
proposal, is the independent observation):

- ``conf``: the mean of the top-k confidences;
- ``above``: how many proposals reach the TaskNet's operating threshold (0, 1, 2, 3 or more);
- ``open_share``: the class-score balance ``p_open / (p_closed + p_open)`` of the ``TOP`` most
  confident proposals, weighted by their confidence;
- ``box_size``: the mean ``sqrt(w * h)`` (normalised) of the same proposals.

Each is binned (quintiles of the pool for the continuous ones, so every bin holds a fifth of
it; one bin per count for ``above``), and the live window's histogram is compared with the
pool's by the population stability index, PSI = sum (live - ref) * ln(live / ref) over the
bins, both histograms smoothed by half a frame per bin (an empty bin stays finite). The drift
score is the largest of the four over a sliding window of ``window`` frames (None until the
window is full). The usual reading of PSI: below 0.1 no shift, 0.1 to 0.25 a moderate one,
above 0.25 a significant one; with a pool and a window of n frames each, an unchanged input
still scores about 4 x 2 / n per statistic by chance (0.04 at n = 200), hence the defaults
(docs/operations.md).
"""
from __future__ import annotations

import json
import logging
import os
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

from perception_common.transport.wire import proposal_rows_problem

__all__ = ["STATISTICS", "TOP", "frame_statistics", "DriftReference", "pool_reference", "population_stability",
           "DriftMonitor"]

log = logging.getLogger("robot_agent.drift")

STATISTICS = ("conf", "above", "open_share", "box_size")
TOP = 5  # proposals per frame whose class balance and size are compared (the ones that become detections)
_ABOVE_EDGES = np.array([0.5, 1.5, 2.5])  # counts 0, 1, 2, 3 or more
_BINS = 5
_SMOOTHING = 0.5  # frames added to every bin of both histograms


def frame_statistics(proposals: np.ndarray, conf_threshold: float) -> dict[str, float]:
    """One frame's proposals float [n, 7] (sorted by conf, descending) -> each statistic's value
    (0.0 for a frame without proposals)."""
    p = np.asarray(proposals, np.float64).reshape(-1, 7)
    if not len(p):
        return dict.fromkeys(STATISTICS, 0.0)
    top = p[:TOP]
    weights = np.maximum(top[:, 4], 1e-9)
    share = top[:, 6] / np.maximum(top[:, 5] + top[:, 6], 1e-9)
    return {"conf": float(p[:, 4].mean()), "above": float((p[:, 4] >= conf_threshold).sum()),
            "open_share": float((share * weights).sum() / weights.sum()),
            "box_size": float(np.sqrt(np.clip(top[:, 2] * top[:, 3], 0.0, None)).mean())}


@dataclass(frozen=True)
class DriftReference:
    """The onboarding pool's statistics: bin edges and each bin's share, per statistic."""

    edges: dict[str, np.ndarray]  # interior bin edges (values < edges[0] fall in bin 0)
    shares: dict[str, np.ndarray]  # each bin's share of the pool's values (sums to 1)
    frames: int
    conf_threshold: float

    @classmethod
    def from_proposals(cls, pool: Iterable[np.ndarray], conf_threshold: float) -> DriftReference:
        per_frame = [frame_statistics(p, conf_threshold) for p in pool]
        if not per_frame:
            raise ValueError("no proposals of the onboarding pool to build the drift reference from")
        edges, shares = {}, {}
        for name in STATISTICS:
            values = np.array([f[name] for f in per_frame])
            e = _ABOVE_EDGES if name == "above" else np.unique(np.quantile(values, np.linspace(0, 1, _BINS + 1)[1:-1]))
            edges[name] = e
            shares[name] = _shares(np.bincount(np.searchsorted(e, values, side="right"), minlength=len(e) + 1))
        return cls(edges, shares, len(per_frame), float(conf_threshold))

    def bins(self, stats: dict[str, float]) -> dict[str, int]:
        """The bin each of one frame's statistics falls in."""
        return {name: int(np.searchsorted(self.edges[name], stats[name], side="right")) for name in STATISTICS}

    def to_json(self) -> dict:
        return {"frames": self.frames, "conf_threshold": self.conf_threshold,
                "edges": {k: v.tolist() for k, v in self.edges.items()},
                "shares": {k: v.tolist() for k, v in self.shares.items()}}

    @classmethod
    def from_json(cls, doc: dict) -> DriftReference:
        """Raises ValueError (KeyError, TypeError included) on a malformed document."""
        edges = {k: np.asarray(doc["edges"][k], np.float64).reshape(-1) for k in STATISTICS}
        shares = {k: np.asarray(doc["shares"][k], np.float64).reshape(-1) for k in STATISTICS}
        for k in STATISTICS:
            if len(shares[k]) != len(edges[k]) + 1 or not (shares[k] > 0).all() or not np.isfinite(shares[k]).all():
                raise ValueError(f"drift reference: {k} needs one positive share per bin")
        return cls(edges, shares, int(doc["frames"]), float(doc["conf_threshold"]))

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.to_json()))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> DriftReference | None:
        """The saved reference, or None (logged) when there is none or it cannot be read."""
        if not path.is_file():
            return None
        try:
            return cls.from_json(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("drift reference %s unreadable (%s); no drift signal until the next onboarding", path.name, e)
            return None


def pool_reference(tasknet: Any, images: Iterable[np.ndarray], k: int, conf_threshold: float,
                   max_frames: int) -> DriftReference | None:
    """The reference of the onboarding pool: the TaskNet's proposals (``tasknet.propose(image,
    k)``, as the frame loop asks) on up to ``max_frames`` of its images; None (logged) when the
    TaskNet answered none of them."""
    pool, failed = [], 0
    for image in islice(images, max_frames):
        try:
            proposals, _meta = tasknet.propose(image, k)
        except Exception as e:  # no TaskNet answer for this image: the others still make a reference
            failed += 1
            log.debug("drift reference: no TaskNet answer (%s)", e)
            continue
        if proposal_rows_problem(np.asarray(proposals)) is None:
            pool.append(np.asarray(proposals, np.float32))
        else:
            failed += 1
    if not pool:
        log.warning("drift reference: the TaskNet answered none of the %d pool images; no drift signal", failed)
        return None
    if failed:
        log.warning("drift reference: %d of %d pool images had no usable TaskNet answer", failed, failed + len(pool))
    return DriftReference.from_proposals(pool, conf_threshold)


def _shares(counts: np.ndarray) -> np.ndarray:
    """Each bin's share of a histogram of frames, smoothed by ``_SMOOTHING`` frames per bin."""
    counts = np.asarray(counts, np.float64) + _SMOOTHING
    return counts / counts.sum()


def population_stability(live_counts: np.ndarray, ref_shares: np.ndarray) -> float:
    """PSI of a histogram of frames (counts, smoothed here) against the reference's shares."""
    live, ref = _shares(live_counts), np.asarray(ref_shares, np.float64)
    return float(np.sum((live - ref) * np.log(live / ref)))


class DriftMonitor:
    """The live window against the reference, frame by frame (on the frame loop's thread).

    ``observe`` adds one frame's proposals and returns True exactly once: on the frame where the
    score first reaches ``threshold`` ("re-adaptation recommended"; latched until a new
    reference is set)."""

    def __init__(self, reference: DriftReference | None, window: int, threshold: float):
        self.window, self.threshold = int(window), float(threshold)
        self.reference: DriftReference | None = None
        self.set_reference(reference)

    def set_reference(self, reference: DriftReference | None) -> None:
        """A new pool to compare with: the window and the recommendation start afresh."""
        self.reference = reference
        self._frames: deque[dict[str, int]] = deque()
        self._totals = None if reference is None else {k: np.zeros(len(v), np.int64) for k, v in reference.shares.items()}
        self.psi: dict[str, float] | None = None
        self.score: float | None = None
        self.recommended = False
        self.observed = 0

    def observe(self, proposals: np.ndarray) -> bool:
        ref = self.reference
        if ref is None or self._totals is None:
            return False
        bins = ref.bins(frame_statistics(proposals, ref.conf_threshold))
        self._frames.append(bins)
        for k, b in bins.items():
            self._totals[k][b] += 1
        if len(self._frames) > self.window:
            for k, b in self._frames.popleft().items():
                self._totals[k][b] -= 1
        self.observed += 1
        if len(self._frames) < self.window:
            return False
        self.psi = {k: round(population_stability(self._totals[k], ref.shares[k]), 4) for k in STATISTICS}
        self.score = max(self.psi.values())
        if self.score >= self.threshold and not self.recommended:
            self.recommended = True
            return True
        return False

    def status(self) -> dict:
        """For health and the summary: the score (None until a window is full), each statistic's
        PSI, the threshold, whether re-adaptation is recommended, the reference's size."""
        return {"score": self.score, "psi": self.psi, "threshold": self.threshold, "recommended": self.recommended,
                "window": self.window, "frames_observed": self.observed,
                "reference_frames": None if self.reference is None else self.reference.frames}
