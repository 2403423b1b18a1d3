"""What one adaptation job trains and is judged on: the robot's datasets (every labelled upload
is one, adapter_registry/datasets.py), chosen by the worker's ``train_on`` setting.

- The new upload is recorded as a dataset (content hash, counts, parent, its held-out frames
  fixed now: ``split_indices`` of its own frames, the split a single upload always had).
- The job's frames are the union of the chosen datasets (``all``, ``latest`` or ``last-N``;
  the new upload always among them). Each dataset keeps its own held-out frames, so no job
  ever trains on frames any job was judged on: the job trains on every chosen dataset's
  training frames and is judged on every chosen dataset's held-out frames (the new ones
  included).
- The **trusted frames** are the held-out frames of the robot's datasets that produced a
  promoted champion (their ``trusted_version``): the gate judges the champion and the new
  candidates on them too (fleet/services/gate.py says why). Trusted frames outside the union
  ride along after it (``JobFrames.samples``), proposed with the rest but never trained on.
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleet.services.upload_blobs import read_upload
from perception_common import CLASS_NAMES
from r2snet.adaptation import split_indices

__all__ = ["TRAIN_ON_HELP", "check_train_on", "chosen", "dataset_fields", "JobFrames", "gather", "record_lineage"]

log = logging.getLogger("fleet.services.lineage")
TRAIN_ON_HELP = ("which of the robot's datasets a job trains on: all, latest (the new upload only) or last-N "
                 "(the N newest, e.g. last-3); the new upload is always one")
_LAST_N = re.compile(r"^last-([1-9][0-9]{0,3})$")


def check_train_on(value: str) -> int | None:
    """``train_on`` -> how many of the newest datasets (None: all); ValueError if malformed."""
    if value == "all":
        return None
    if value == "latest":
        return 1
    m = _LAST_N.match(value) if isinstance(value, str) else None
    if m is None:
        raise ValueError(f"must be all, latest or last-N (N >= 1), got {value!r}")
    return int(m.group(1))


def chosen(datasets: list, new: Any, train_on: str) -> list:
    """The datasets a job trains on, oldest first, the new one last (``datasets``: the robot's,
    oldest first)."""
    n = check_train_on(train_on)
    earlier = [d for d in datasets if d.id != new.id]
    keep = earlier if n is None else earlier[max(0, len(earlier) - (n - 1)):] if n > 1 else []
    return [*keep, new]


def dataset_fields(samples: list, holdout: float, seed: int) -> dict:
    """A new upload's counts and fixed held-out frames (the fields ``store.datasets.record`` takes)."""
    labels = np.concatenate([np.asarray(s.labels, np.int64).reshape(-1) for s in samples]) if samples else np.zeros(0)
    counts = np.bincount(labels.astype(np.int64), minlength=len(CLASS_NAMES)) if len(labels) else np.zeros(len(CLASS_NAMES))
    return {"n_images": len(samples), "boxes_per_class": {c: int(counts[i]) for i, c in enumerate(CLASS_NAMES)},
            "heldout": split_indices(len(samples), holdout, seed)[1]}


@dataclass
class JobFrames:
    """One job's frames: ``samples`` (the chosen datasets in order, then the trusted frames of
    datasets outside them); ``train`` / ``test``: indices into it; ``trusted``: the indices of
    the trusted frames (empty: the robot has none yet)."""

    samples: list
    train: list[int]
    test: list[int]
    trusted: list[int]
    datasets: list  # the chosen datasets, the new upload's last
    new: Any
    skipped: list[int] = field(default_factory=list)  # ids of earlier datasets whose frames could not be read

    def describe(self) -> dict:
        """For the job result and the version's metrics: which datasets, how many frames."""
        return {"new": self.new.id, "trained_on": [d.id for d in self.datasets], "n_train": len(self.train),
                "n_test": len(self.test), "n_trusted": len(self.trusted), "skipped": self.skipped}


def gather(store: Any, robot_id: str, payload: dict, new_samples: list, holdout: float, seed: int, train_on: str,
           job_id: int | None = None) -> JobFrames:
    """Record the new upload and collect the job's frames (see the module docstring)."""
    new = store.datasets.record(robot_id, payload["upload_sha256"], blobs=list(payload.get("blobs") or []),
                                job_id=job_id, **dataset_fields(new_samples, holdout, seed))
    if new.n_images != len(new_samples):  # the content hash names these frames: a mismatch is a broken store
        raise RuntimeError(f"dataset {new.id} has {new.n_images} frames recorded, its upload {len(new_samples)}")
    every = store.datasets.of_robot(robot_id)
    frames = JobFrames([], [], [], [], [], new)
    cache = {new.id: new_samples}
    for d in chosen(every, new, train_on):
        samples = _samples(store, d, cache, frames)
        if samples is None:
            continue
        held = set(d.heldout)
        if d.id in (t.id for t in every if t.trusted_version is not None):
            frames.trusted += [len(frames.samples) + i for i in sorted(held)]
        frames.train += [len(frames.samples) + i for i in range(len(samples)) if i not in held]
        frames.test += [len(frames.samples) + i for i in sorted(held)]
        frames.samples += samples
        frames.datasets.append(d)
    for d in every:
        if d.trusted_version is not None and d not in frames.datasets:
            samples = _samples(store, d, cache, frames)
            if samples is not None:
                frames.trusted += range(len(frames.samples), len(frames.samples) + len(d.heldout))
                frames.samples += [samples[i] for i in d.heldout]
    return frames


def _samples(store: Any, d: Any, cache: dict, frames: JobFrames) -> list | None:
    """A dataset's frames from the artifact store; None (and noted) when they cannot be read."""
    if d.id in cache:
        return cache[d.id]
    try:
        samples = read_upload(store.artifacts, {"upload_sha256": d.fingerprint})
    except Exception as e:  # a dataset whose blobs are gone: train and judge without it, say so
        log.warning("dataset %s of %s unreadable (%s): the job goes on without it", d.id, d.robot_id, e)
        frames.skipped.append(d.id)
        return None
    if len(samples) != d.n_images:
        log.warning("dataset %s of %s has %d frames, %d recorded: the job goes on without it", d.id, d.robot_id,
                    len(samples), d.n_images)
        frames.skipped.append(d.id)
        return None
    cache[d.id] = samples
    return samples


def record_lineage(store: Any, robot_id: str, version: int, datasets: Any, promoted: bool) -> None:
    """The datasets ``version`` was trained on (``JobFrames.describe()``, kept in its metrics);
    once it is promoted, the new upload's held-out frames become trusted. Idempotent: a job
    resumed after its worker died repeats it."""
    if not isinstance(datasets, dict):  # a version registered before dataset lineage
        return
    store.datasets.link_version(robot_id, version, datasets.get("trained_on") or [])
    if promoted and datasets.get("new") is not None:
        store.datasets.mark_trusted(robot_id, int(datasets["new"]), version)
