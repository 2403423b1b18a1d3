"""Domain-randomised buildings and the anchored-prior experiment (fleet/experiments/anchored_prior.py)."""
import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from early_commands import early_result

from fleet.cli.main import main
from fleet.experiments.anchored_prior import AnchoredPriorConfig
from fleet.sim.environment import Environment
from fleet.sim.randomise import SEED_OFFSET, random_environment
from fleet.sim.render import render_frame
from r2snet.anchored import AnchoredData, AnchoredHead, door_keepers, door_targets, head_loss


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
    assert door_targets("binary", relabel, iou) == (None, None)  # every box at IoU >= 0.5
    assert torch.allclose(door_targets("soft", relabel, iou)[0], torch.tensor([[0.0, 0.5, 1.0, 0.375]]))
    assert torch.allclose(door_targets("iou", relabel, iou)[0], torch.tensor([[0.0, 0.5, 0.9, 0.0]]))
    # keeper: proposal 2 is its door's best box; proposal 1 (same door, worse) leaves the door term
    target, weight = door_targets("keeper", relabel, iou, torch.tensor([[False, False, True, False]]))
    assert target.tolist() == [[0.0, 0.0, 1.0, 0.0]] and weight.tolist() == [[1.0, 0.0, 1.0, 1.0]]


def test_keepers_are_each_doors_best_valid_proposal():
    # one 100x100 image, one door at [10, 10, 50, 90]; proposals as normalised cxcywh
    props = torch.tensor([[[0.30, 0.50, 0.40, 0.80, 0.9, 1, 0], [0.31, 0.50, 0.40, 0.80, 0.8, 1, 0],
                           [0.80, 0.20, 0.10, 0.10, 0.7, 1, 0], [0.30, 0.50, 0.40, 0.80, 0.9, 1, 0]]])
    valid = torch.tensor([[False, True, True, True]])  # row 0 is padding even though it fits best
    data = AnchoredData(torch.zeros(1, 4, 21), None, props, valid, torch.tensor([[0, 1, 0, 1]]),
                        [SimpleNamespace(boxes=np.array([[10.0, 10.0, 50.0, 90.0]]), width=100, height=100)])
    iou, keeper = door_keepers(data)
    assert keeper.tolist() == [[False, False, False, True]]
    assert iou[0, 2] == 0.0 and iou[0, 3] > 0.99


def test_config_refuses_bad_targets_and_splits():
    with pytest.raises(ValueError, match="AnchoredPriorConfig.targets must be among"):
        AnchoredPriorConfig(targets=("focal",))
    with pytest.raises(ValueError, match="AnchoredPriorConfig.val_buildings"):
        AnchoredPriorConfig(n_buildings=4, val_buildings=4)


def _tiny_run_argv(out_dir: Path) -> list[str]:
    return [sys.executable, "-m", "fleet", "experiments", "anchored-prior", "--n-buildings", "3", "--frames-per-building", "3",
            "--val-buildings", "1", "--epochs", "1", "--n-boot", "20", "--out", str(out_dir / "prior.json"), "--json"]


# the tiny run trains four heads (~2.5 s of one core): conftest starts it when collection ends,
# beside the rest of the suite
EARLY_COMMANDS = {"anchored_prior_tiny_run": _tiny_run_argv}


@pytest.mark.integration  # a training run in a process of its own (~7 CPU-s)
def test_tiny_run_from_the_cli_reports_every_target():
    rc, stdout, stderr, out_dir = early_result("anchored_prior_tiny_run", _tiny_run_argv)
    assert rc == 0, stderr[-2000:]
    doc = json.loads(stdout)
    assert json.loads((out_dir / "prior.json").read_text()) == doc
    assert doc["n_train_frames"] == 6 and doc["n_val_frames"] == 3
    assert set(doc["targets"]) == {"binary", "soft", "iou", "keeper"}
    for hist in doc["targets"].values():
        assert [h["epoch"] for h in hist] == [1] and math.isfinite(hist[0]["val_loss"])
    assert math.isfinite(doc["untrained"]["map_full"]) and 0 <= doc["untrained"]["door_ap"] <= 100
    with pytest.raises(SystemExit) as e:  # argparse refuses an unknown door target
        main(["experiments", "anchored-prior", "--targets", "focal"])
    assert e.value.code == 2


def test_the_keeper_target_leaves_a_doors_other_boxes_out_of_the_door_term():
    torch.manual_seed(0)
    props = torch.tensor([[[0.30, 0.50, 0.40, 0.80, 0.9, 0.8, 0.2], [0.32, 0.50, 0.40, 0.80, 0.6, 0.8, 0.2],
                           [0.80, 0.20, 0.10, 0.10, 0.7, 0.5, 0.5]]])
    data = AnchoredData(torch.randn(1, 3, 21), None, props, torch.ones(1, 3, dtype=torch.bool), torch.tensor([[1, 1, 0]]),
                        [SimpleNamespace(boxes=np.array([[10.0, 10.0, 50.0, 90.0]]), width=100, height=100)])
    keeper = door_keepers(data)[1].float()
    assert keeper.tolist() == [[1.0, 0.0, 0.0]]  # box 1 also matches the door (IoU >= 0.5) but is not its best
    head = AnchoredHead()
    loss = lambda p: head_loss(head, data.x, p, data.valid, data.relabel, keeper,  # noqa: E731
                               (data.relabel == 0).float() + keeper).item()
    moved = props.clone()
    moved[0, 1, 4] = 0.1  # the duplicate's confidence: no part of the loss may depend on it
    assert loss(moved) == pytest.approx(loss(props))
    moved[0, 2, 4] = 0.1  # the background box's confidence does count
    assert loss(moved) != pytest.approx(loss(props))
