"""The simulator's ground truth playing the person who labels (for tests, the demo and the
selection experiment).

A frame the agent recorded from the simulated camera has the source id ``sim:<env>:<seed>``
(robot_agent/sources.py, SampleStream); rendering that environment at that seed again
(fleet.sim.render.render_frame) gives the same image with its true doors. The labeller checks
that the rendering is the recorded image before it trusts the truth: a frame from elsewhere, or
a renderer that changed since, is refused rather than labelled wrongly.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from fleet.labelling.errors import LabellingError
from fleet.sim.environment import Environment, load_environment
from fleet.sim.render import render_frame
from perception_common.recording import RecordedFrame, RecordingError
from perception_common.samples import Sample

__all__ = ["MAX_MEAN_DIFF", "parse_sim_source", "SimLabeller"]

MAX_MEAN_DIFF = 1.0  # grey levels: the recording is lossless PNG, so the same frame differs by 0


def parse_sim_source(source_id: str) -> tuple[str, int]:
    """``sim:<env>:<seed>`` -> (env, seed); the env may itself contain ':' (a file path)."""
    kind, _, rest = source_id.partition(":")
    env, _, seed = rest.rpartition(":")
    if kind != "sim" or not env or not seed.isdigit():
        raise LabellingError("bad_source", f"source {source_id!r:.80} is not a simulated frame (sim:<env>:<seed>)")
    return env, int(seed)


class SimLabeller:
    """Labels recorded simulated frames with their true doors."""

    def __init__(self) -> None:
        self._env = lru_cache(maxsize=16)(self._load)

    @staticmethod
    def _load(name: str) -> Environment:
        try:
            return load_environment(name)
        except (LookupError, ValueError, OSError) as e:
            raise LabellingError("bad_source", f"environment {name!r:.60}: {e}") from None

    def truth(self, source_id: str) -> Sample:
        env, seed = parse_sim_source(source_id)
        return render_frame(self._env(env), seed)

    def label(self, frame: RecordedFrame) -> Sample:
        """The recorded image with its true boxes (image id: the frame's file stem)."""
        try:
            image = frame.load_image()
        except RecordingError as e:
            raise LabellingError("bad_recording", str(e)) from None
        truth = self.truth(frame.source_id)
        if truth.image.shape != image.shape or float(np.abs(truth.image.astype(np.int16) - image).mean()) > MAX_MEAN_DIFF:
            raise LabellingError("bad_source", f"frame {frame.image_path.name}: the rendering of {frame.source_id!r:.80} "
                                 "is not the recorded image")
        return Sample(image, truth.boxes, truth.labels, frame.image_path.stem, truth.difficult,
                      meta={"source_id": frame.source_id})

    def label_all(self, frames: list[RecordedFrame]) -> list[Sample]:
        return [self.label(f) for f in frames]
