"""The TaskNet's detection head fine-tuned on one robot's samples, the rest frozen: the
paper's head fine-tuning baseline (fleet/experiments/paper.py, yardstick.py's ``head_ft``).
Beside it in ``training``: the whole TaskNet fine-tuned (``finetune_tasknet``)."""
from __future__ import annotations

import copy
from collections.abc import Sequence

import torch

from cloud_tasknet.model import TaskNet
from cloud_tasknet.training import TaskNetTrainConfig, assign_targets, calibrate, detection_loss, prepare_samples
from perception_common.samples import Sample

__all__ = ["finetune_tasknet_head"]


def finetune_tasknet_head(tasknet: TaskNet, samples: Sequence[Sample], epochs: int = 30, lr: float = 1e-3,
                          batch_size: int = 16, seed: int = 0, flip: bool = True, recalibrate: bool = True) -> TaskNet:
    """A copy of the TaskNet whose detection head (head convs, class and box outputs) is
    fine-tuned on ``samples`` with the TaskNet's own loss; the backbone and FPN stay frozen,
    their outputs cached once per image (and once mirrored). The confidence calibration is
    then refitted on the same samples (``recalibrate``)."""
    model = copy.deepcopy(tasknet).eval()
    tcfg = TaskNetTrainConfig()
    mc = model.config
    data = prepare_samples(samples, mc.input_width, mc.input_height)
    w = mc.input_width

    def feats_of(images_u8):
        out = []
        with torch.no_grad():
            for a in range(0, len(images_u8), 32):
                x = images_u8[a:a + 32].permute(0, 3, 1, 2).float()
                out.append([f.clone() for f in model.features(x)])
        return [torch.cat([o[i] for o in out]) for i in range(3)]

    feats = feats_of(data.images)
    feats_flip = feats_of(data.images.flip(2)) if flip else None
    with torch.no_grad():
        _, _, anchors = model(torch.zeros(1, 3, mc.input_height, w))

    def targets(boxes_list, idx):
        t = [assign_targets(anchors, b, data.labels[i], data.difficult[i], tcfg.pos_iou, tcfg.neg_iou) for b, i in zip(boxes_list, idx)]
        return torch.stack([x[0] for x in t]), torch.stack([x[1] for x in t])

    plain = targets(data.boxes, range(len(samples)))
    mirrored = None
    if flip:
        fb = [torch.stack([w - b[:, 2], b[:, 1], w - b[:, 0], b[:, 3]], 1) if len(b) else b for b in data.boxes]
        mirrored = targets(fb, range(len(samples)))
    params = list(model.head.parameters()) + list(model.cls_out.parameters()) + list(model.box_out.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    model.head.train()
    n = len(samples)
    for _ in range(epochs):
        perm = torch.randperm(n, generator=gen)
        for a in range(0, n, batch_size):
            idx = perm[a:a + batch_size]
            use_flip = flip and bool(torch.rand(1, generator=gen) < 0.5)
            src, (ct, bt) = (feats_flip, mirrored) if use_flip else (feats, plain)
            logits, deltas = [], []
            for p in (src[0][idx], src[1][idx], src[2][idx]):
                h = model.head(p)
                logits.append(model.cls_out(h).permute(0, 2, 3, 1).reshape(len(idx), -1, 3))
                deltas.append(model.box_out(h).permute(0, 2, 3, 1).reshape(len(idx), -1, 4))
            loss, _ = detection_loss(torch.cat(logits, 1), torch.cat(deltas, 1), ct[idx], bt[idx],
                                     tcfg.neg_ratio, tcfg.min_neg, tcfg.box_loss_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    model.eval()
    if recalibrate:  # the new head's logits need their own confidence map (fit on the same samples)
        try:
            calibrate(model, samples)
        except ValueError:
            pass  # too few detections to fit: keep the general calibration
    return model
