"""The settings every experiment that proposes with the deployed TaskNet starts with (the
randomised buildings', fleet/experiments/buildings.py, and the target environments',
fleet/experiments/environment_runs.py): its weights and how many proposals per image it hands
on. Each experiment's config adds its own fields after these."""
from __future__ import annotations

from dataclasses import dataclass

from perception_common.config import check_types, require, setting

__all__ = ["ProposalSettings"]


@dataclass
class ProposalSettings:
    k: int = setting(30, "TaskNet proposals per image")
    tasknet: str = setting("weights/tasknet_general.safetensors", "TaskNet weights")

    def __post_init__(self) -> None:
        check_types(self)
        require(self, "k", self.k >= 1, "must be >= 1")
