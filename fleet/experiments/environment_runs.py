"""The settings every experiment on the simulated target environments has (``yardstick``,
``selection``), after the TaskNet's (fleet/experiments/proposal_settings.py): the environments,
the pre-trained R2SNet and image branch, the bootstrap, and where the renders come from. Each
experiment's config adds its own fields after these."""
from __future__ import annotations

from dataclasses import dataclass

from fleet.experiments.proposal_settings import ProposalSettings
from fleet.sim.environment import TARGET_ENVIRONMENTS
from perception_common.config import require, setting

__all__ = ["EnvironmentRunConfig"]


@dataclass
class EnvironmentRunConfig(ProposalSettings):
    envs: tuple[str, ...] = setting((), "environment names or JSON files (empty: the 4 target environments)")
    n_boot: int = setting(1000, "bootstrap resamples of the test frames (the intervals)")
    pretrained: str | None = setting(None, "pre-trained R2SNet weights (none: weights/r2snet_pretrained.safetensors)")
    cache_dir: str | None = setting(None, "sim render cache (none: the sim's default)")
    workers: int = setting(2, "render processes")
    image_branch_prior: str | None = setting("weights/image_branch_prior.safetensors", "anchored_image: the pre-trained image branch "
                                             "it starts from (`fleet experiments image-branch-prior`; none: a fresh branch)")

    def __post_init__(self) -> None:
        super().__post_init__()
        self.envs = tuple(self.envs)
        for name in ("n_boot", "workers"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")

    def environments(self) -> tuple[str, ...]:
        """The environments to run: ``envs``, or the target environments where it is empty."""
        return self.envs or tuple(TARGET_ENVIRONMENTS)
