"""The image branch pre-trained on domain-randomised buildings (`fleet experiments image-branch-prior`).

The anchored adapter's image branch (r2snet/image_branch.py) learns open / closed from a
robot's ~300 pool frames, starting from random weights. Here it is first trained on the
deployed TaskNet's door proposals over many randomised buildings (fleet/sim/randomise.py; no
target or evaluation environment, no frame of theirs), with the adapter's own loss, crops and
augmentation (``r2snet.image_branch_training.train_rows``), but with no anchored head (its
residual is zero there). The adapter then starts its convolutions and hidden layer from these
weights, L2-SP pulls them back toward them, and its last layer still starts at zero
(``ImageBranchTrainConfig.prior``): an untrained adapter still equals the TaskNet.

Written: the branch's tensors (``r2snet.image_branch.branch_state``) as safetensors at
``out``, and beside it a JSON file with the config, the reproduce command and the held-out
class accuracy per epoch (every ``val_every``-th building, held out by building).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from cloud_tasknet.inference import ProposalModel
from fleet.experiments.buildings import BuildingsConfig, Log, render_buildings
from perception_common.config import require, setting
from r2snet.image_branch import CONTEXT, CROP_HW, branch_meta, branch_state, proposal_crops
from r2snet.image_branch_training import ImageBranchTrainConfig, train_rows
from r2snet.model import load_pretrained
from r2snet.training import normalise

__all__ = ["ImageBranchPriorConfig", "door_rows", "run_image_branch_prior"]


@dataclass
class ImageBranchPriorConfig(BuildingsConfig):
    val_every: int = setting(10, "every val_every-th building (numbers val_every-1, 2*val_every-1, ...) is held out for the class accuracy")
    epochs: int = setting(8, "training epochs")
    out: str = setting("weights/image_branch_prior.safetensors", "where the branch's weights are written")

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self, "val_every", 2 <= self.val_every <= self.n_buildings, f"must lie in 2..n_buildings ({self.n_buildings})")
        require(self, "epochs", self.epochs >= 1, "must be >= 1")


def door_rows(cfg: ImageBranchPriorConfig, tasknet, log: Log = print) -> dict[str, torch.Tensor]:
    """Render every building, propose, and keep the proposals on a door -> {"crops" (half
    precision), "meta", "ratio" (the TaskNet's open / closed log-ratio), "target" (1 open),
    "building"}."""
    image_size = load_pretrained(None).config
    rows: dict[str, list] = {k: [] for k in ("crops", "meta", "ratio", "target", "building")}
    for b in range(cfg.n_buildings):
        data, _ = render_buildings(cfg, [b], tasknet, image_size)
        on_door = data.valid & (data.relabel > 0)
        p = data.proposals[on_door]
        rows["crops"].append(proposal_crops(normalise(data.images), data.proposals, CROP_HW, CONTEXT)[on_door].half())
        rows["meta"].append(branch_meta(data.proposals)[on_door])
        rows["ratio"].append(torch.log(p[:, 6] + 1e-12) - torch.log(p[:, 5] + 1e-12))
        rows["target"].append((data.relabel[on_door] == 2).float())
        rows["building"].append(torch.full((len(p),), b))
        if b % 25 == 24:
            log(f"  buildings 0..{b}: {sum(len(t) for t in rows['target'])} door proposals")
    return {k: torch.cat(v) for k, v in rows.items()}


@torch.no_grad()
def _accuracy(branch, rows: dict, mask: torch.Tensor) -> float:
    branch.eval()
    crops, meta, ratio, target = (rows[k][mask] for k in ("crops", "meta", "ratio", "target"))
    logit = torch.cat([branch(crops[a:a + 512].float(), meta[a:a + 512]) for a in range(0, len(meta), 512)]) + ratio
    return float(((logit > 0).float() == target).float().mean() * 100)


def run_image_branch_prior(cfg: ImageBranchPriorConfig, log: Log = print) -> dict:
    """-> {"config", "rows", "tasknet_accuracy", "held_out_accuracy" {epoch: %}, "seconds"};
    the weights are written to ``cfg.out``, this document beside them (.json)."""
    from safetensors.torch import save_file

    t0 = time.monotonic()
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    log(f"image branch prior: {cfg.n_buildings} randomised buildings x {cfg.frames_per_building} frames")
    rows = door_rows(cfg, tasknet, log)
    held = rows["building"] % cfg.val_every == cfg.val_every - 1
    train = ~held
    tcfg = ImageBranchTrainConfig(seed=cfg.seed)
    epochs = list(range(1, cfg.epochs + 1))
    branch, states, history = train_rows(rows["crops"][train], rows["meta"][train], rows["ratio"][train],
                                         rows["target"][train], cfg.epochs, tcfg, checkpoints=epochs)
    accuracy = {}
    for e in epochs:
        b = tcfg.new_branch()
        b.load_state_dict(states[e])
        accuracy[e] = round(_accuracy(b, rows, held), 2)
        log(f"  epoch {e}: loss {history[e - 1]:.4f}, held-out class accuracy {accuracy[e]:.1f} %")
    tasknet_acc = float(((rows["ratio"][held] > 0).float() == rows["target"][held]).float().mean() * 100)
    doc = {"config": asdict(cfg), "rows": {"train": int(train.sum()), "held_out": int(held.sum())},
           "tasknet_accuracy": round(tasknet_acc, 2), "held_out_accuracy": accuracy, "loss": history,
           "reproduce": f"fleet experiments image-branch-prior --n-buildings {cfg.n_buildings} "
                        f"--frames-per-building {cfg.frames_per_building} --epochs {cfg.epochs} --seed {cfg.seed}",
           "seconds": round(time.monotonic() - t0, 1)}
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(branch_state(branch), str(out), metadata={"kind": "image_branch_prior", "epochs": str(cfg.epochs)})
    out.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc
