"""The image branch pre-trained on randomised buildings, end to end on a few frames."""

import json

import pytest

from fleet.experiments.image_branch_prior import ImageBranchPriorConfig, run_image_branch_prior
from perception_common.config import ConfigError
from r2snet.image_branch import load_branch_prior
from r2snet.image_branch_training import ImageBranchTrainConfig


@pytest.mark.integration  # a real (tiny) pre-training of the branch over rendered buildings
def test_prior_on_a_few_frames_writes_a_branch_the_adapter_starts_from(tmp_path):
    out = tmp_path / "prior.safetensors"
    cfg = ImageBranchPriorConfig(n_buildings=3, frames_per_building=3, val_every=3, epochs=2, out=str(out))
    doc = run_image_branch_prior(cfg, log=lambda _: None)
    assert doc["rows"]["train"] > 0 and doc["rows"]["held_out"] > 0 and set(doc["held_out_accuracy"]) == {1, 2}
    assert json.loads(out.with_suffix(".json").read_text())["reproduce"].startswith("fleet experiments image-branch-prior")
    branch = ImageBranchTrainConfig(prior=load_branch_prior(str(out))).new_branch()
    assert float(branch.out.weight.detach().abs().sum()) == 0.0 and float(branch.conv[0].weight.detach().abs().sum()) > 0


def test_prior_config_refuses_holding_out_every_building():
    with pytest.raises(ConfigError, match="val_every"):
        ImageBranchPriorConfig(n_buildings=3, val_every=4)
