"""The settings every experiment on the simulated target environments has (``yardstick``,
``selection``): the environments, the deployed TaskNet and its proposals, the pre-trained
R2SNet and image branch, the bootstrap, and where the renders come from. Each experiment's
config adds its own fields after these."""
from __future__ import annotations

from dataclasses import dataclass

from fleet.sim.environment import TARGET_ENVIRONMENTS
from perception_common.config import check_types, require, setting

__all__ = ["EnvironmentRunConfig"]


@dataclass
class EnvironmentRunConfig:
    envs: tuple[str, ...] = setting((), "environment names or JSON files (empty: the 4 target environments)")
    k: int = setting(30, "TaskNet proposals per image")
    n_boot: int = setting(1000, "bootstrap resamples of the test frames (the intervals)")
    tasknet: str = setting("weights/tasknet_general.safetensors", "TaskNet weights")
    pretrained: str | None = setting(None, "pre-trained R2SNet weights (none: weights/r2snet_pretrained.safetensors)")
    cache_dir: str | None = setting(None, "sim render cache (none: the sim's default)")
    workers: int = setting(2, "render processes")
    image_branch_prior: str | None = setting("weights/image_branch_prior.safetensors", "anchored_image: the pre-trained image branch "
                                             "it starts from (`fleet experiments image-branch-prior`; none: a fresh branch)")

    def __post_init__(self) -> None:
        check_types(self)
        self.envs = tuple(self.envs)
        for name in ("k", "n_boot", "workers"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")

    def environments(self) -> tuple[str, ...]:
        """The environments to run: ``envs``, or the target environments where it is empty."""
        return self.envs or tuple(TARGET_ENVIRONMENTS)
