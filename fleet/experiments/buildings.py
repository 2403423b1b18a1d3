"""The domain-randomised buildings the two prior experiments learn from (``anchored_prior``,
``image_branch_prior``): how many, how many frames each, and the deployed TaskNet's proposals
on them (fleet/sim/randomise.py; no target or evaluation environment, no frame of theirs)."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from fleet.experiments.proposal_settings import ProposalSettings
from fleet.sim.dataset import render_samples
from fleet.sim.randomise import random_environment
from perception_common.config import require, setting
from r2snet.model import R2SNetConfig
from r2snet.training import R2SData, build_data

__all__ = ["Log", "BuildingsConfig", "render_buildings"]

Log = Callable[[str], None]


@dataclass
class BuildingsConfig(ProposalSettings):
    """The settings every experiment on the randomised buildings has; each one adds its own."""

    n_buildings: int = setting(150, "domain-randomised buildings rendered")
    frames_per_building: int = setting(16, "frames rendered per building")
    seed: int = setting(0, "seed of the rendering, the training and any bootstrap")

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self, "frames_per_building", self.frames_per_building >= 1, "must be >= 1")


def render_buildings(cfg: BuildingsConfig, buildings: Sequence[int], tasknet, image_size: R2SNetConfig) -> tuple[R2SData, list[int]]:
    """Render ``buildings`` (``cfg.frames_per_building`` frames each) and propose on every frame
    -> (their R2SNet data at ``image_size``, the building of each frame)."""
    samples, building = [], []
    for b in buildings:
        frames = render_samples(random_environment(b), cfg.frames_per_building, cfg.seed)
        samples += frames
        building += [b] * len(frames)
    return build_data(samples, tasknet.propose_topk([s.image for s in samples], cfg.k), cfg.k, image_size), building
