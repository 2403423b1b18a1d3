"""Domain-randomised buildings and the anchored-prior experiment (fleet/experiments/anchored_prior.py)."""
import json
import math
import subprocess
import sys

import pytest
import torch

from fleet.experiments.anchored_prior import AnchoredPriorConfig, door_targets
from fleet.sim.environment import Environment
from fleet.sim.randomise import SEED_OFFSET, random_environment
from fleet.sim.render import render_frame


def test_random_buildings_are_valid_reproducible_and_differ():
    a, again, b = random_environment(3), random_environment(3), random_environment(4)
    assert a.to_dict() == again.to_dict()
    assert a.to_dict() != b.to_dict()
    assert a.seed >= SEED_OFFSET and a.seed != b.seed
    Environment.from_dict(a.to_dict())  # survives the file round trip (validated)
    frame = render_frame(a, 0)
    assert frame.image.shape == (240, 320, 3)
    with pytest.raises(ValueError):
        random_environment(-1)


def test_door_targets_on_hand_built_ious():
    relabel = torch.tensor([[0, 1, 2, 0]])
    iou = torch.tensor([[0.2, 0.5, 0.9, 0.45]])
    assert door_targets("binary", relabel, iou) is None  # the shipped loss: IoU >= 0.5
    assert torch.allclose(door_targets("soft", relabel, iou), torch.tensor([[0.0, 0.5, 1.0, 0.375]]))
    assert torch.allclose(door_targets("iou", relabel, iou), torch.tensor([[0.0, 0.5, 0.9, 0.0]]))


def test_config_refuses_bad_targets_and_splits():
    with pytest.raises(ValueError, match="door targets"):
        AnchoredPriorConfig(targets=("focal",))
    with pytest.raises(ValueError, match="val_buildings"):
        AnchoredPriorConfig(n_buildings=4, val_buildings=4)


def test_tiny_run_from_the_cli_reports_every_target(tmp_path):
    out = tmp_path / "prior.json"
    r = subprocess.run([sys.executable, "-m", "fleet.cli.main", "experiments", "anchored-prior", "--n-buildings", "3",
                        "--frames-per-building", "3", "--val-buildings", "1", "--epochs", "1", "--n-boot", "20",
                        "--out", str(out), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(r.stdout)
    assert json.loads(out.read_text()) == doc
    assert doc["n_train_frames"] == 6 and doc["n_val_frames"] == 3
    assert set(doc["targets"]) == {"binary", "soft", "iou"}
    for hist in doc["targets"].values():
        assert [h["epoch"] for h in hist] == [1] and math.isfinite(hist[0]["val_loss"])
    assert math.isfinite(doc["untrained"]["map_full"])
