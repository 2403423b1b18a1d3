"""Why R2SNet loses to the TaskNet over the full precision-recall curve: a diagnosis on the
experiments' protocol (per environment 400 frames, seeded 75 / 25 split, R2S^30_75 adapted for
60 epochs with BFNet frozen, as ``fleet experiments run`` does).

    .venv/bin/python benchmarks/diag_r2snet_ranking.py [--env e2_wood_apartment ...] [--epochs 60] [--lr 1e-3] [--threads 2]
        [--pretrained weights/r2snet_pretrained.safetensors]

Prints, per environment and as a mean:
- full-curve mAP (no threshold) of the TaskNet and of R2SNet under several rankings of the
  same network outputs: ``soft`` (the experiments' soft decoding, P(door) x E[IoU] x P(object)),
  ``no_sup`` (without the suppression factor), ``p_class`` (the relabel probability of the
  chosen door class: the probability that the box is a true positive of that class at IoU 0.5),
  ``tn_label`` (the TaskNet's label scored by R2SNet's probability of that label);
- the same for the pre-trained R2SNet before adaptation, and for the adapted one on its own
  training frames (how much it memorised);
- label accuracy on proposals that overlap a door (IoU >= 0.5): the TaskNet's class against
  R2SNet's door class;
- the strength of the leave-one-out TaskNets that produced the pre-training proposals (from the
  pre-trained weights' JSON) next to the deployed TaskNet's (from its JSON).
Nothing is written; figures are for the README's discussion of the full-curve result.
"""
from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np
import torch

from cloud_tasknet.inference import ProposalModel
from fleet.experiments.paper import protocol_split
from fleet.sim.dataset import load_or_render
from fleet.sim.environment import TARGET_ENVIRONMENTS, load_environment
from perception_common.metrics import detection_metrics
from perception_common.runtime.malloc import tune_malloc
from r2snet.model import load_pretrained
from r2snet.refine import RefineConfig, _softmax, decode_heads, postprocess, tasknet_baseline
from r2snet.training import R2STrainConfig, build_data, compute_features, predict_outputs, train_r2snet

RANKINGS = ("soft", "no_sup", "p_class", "tn_label")


def rank_outputs(proposals, valid, outputs, ranking: str):
    """One image's head logits -> (labels [k], scores [k]) under ``ranking``; labels -1 = dropped."""
    if ranking in ("soft", "no_sup"):  # the refiner's own soft decoding, with or without the suppression head
        heads = ("relabel", "rescore", "suppress") if ranking == "soft" else ("relabel", "rescore")
        labels, score = decode_heads(proposals, outputs, RefineConfig(k=len(proposals), confidence="soft", heads=heads))
        return np.where(valid, labels, -1), score
    rel = _softmax(outputs["relabel"])
    if ranking == "p_class":
        label = np.argmax(rel[:, 1:], axis=1)
    elif ranking == "tn_label":
        label = np.argmax(proposals[:, 5:7], axis=1)
    else:
        raise ValueError(ranking)
    return np.where(valid, label, -1), rel[np.arange(len(rel)), label + 1].astype(np.float32)


def full_curve(data, outputs=None) -> dict[str, float]:
    """Full-curve mAP of the TaskNet (outputs None: its top-k proposals -> NMS, no threshold) or
    of every ranking of ``outputs``."""
    P, V = data.proposals.numpy(), data.valid.numpy()
    result = {}
    for ranking in (("tasknet",) if outputs is None else RANKINGS):
        dets = []
        for i, s in enumerate(data.samples):
            if outputs is None:
                d = tasknet_baseline(data.raw_proposals[i], s.width, s.height, data.k, 0.5, 0.0)
            else:
                labels, scores = rank_outputs(P[i], V[i], {n: v[i] for n, v in outputs.items()}, ranking)
                d = postprocess(P[i][:, :4], labels, scores, s.width, s.height, 0.5, 0.0)
            dets.append((d.boxes, d.scores, d.labels))
        result[ranking] = float(detection_metrics(dets, data.samples, 0.0, nms_iou=None)["map_full"])
    return result


def label_accuracy(data, outputs) -> dict[str, float]:
    """% of door-overlapping proposals (relabel target > 0) whose class is right."""
    target, V = data.relabel.numpy(), data.valid.numpy()
    m = (target > 0) & V
    r2s = np.argmax(outputs["relabel"][..., 1:], -1) + 1
    tn = np.argmax(data.proposals.numpy()[..., 5:7], -1) + 1
    return {"tasknet": float((tn[m] == target[m]).mean() * 100), "r2snet": float((r2s[m] == target[m]).mean() * 100)}


def environment(name: str, args, tasknet, pretrained) -> dict:
    samples = load_or_render(load_environment(name), args.n, args.seed, None, 2)
    pool, test_idx = protocol_split(len(samples), 0.25, args.seed)
    props = tasknet.propose_topk([s.image for s in samples], args.k)
    data = lambda idx: build_data([samples[i] for i in idx], [props[i] for i in idx], args.k, pretrained.config)  # noqa: E731
    train, test = data(pool), data(test_idx)
    f_train = compute_features(pretrained.bfnet, train.images)
    f_flip = compute_features(pretrained.bfnet, train.images, flip=True)
    f_test = compute_features(pretrained.bfnet, test.images)
    t = time.monotonic()
    model = copy.deepcopy(pretrained)
    hist = train_r2snet(model, train, R2STrainConfig(epochs=args.epochs, batch_size=16, lr=args.lr, seed=args.seed), features=(f_train, f_flip))
    pre_out = predict_outputs(pretrained, test, f_test)
    test_out, train_out = predict_outputs(model, test, f_test), predict_outputs(model, train, f_train)
    return {
        "tasknet_test": full_curve(test)["tasknet"], "tasknet_train": full_curve(train)["tasknet"],
        "pretrained_test": full_curve(test, pre_out), "adapted_test": full_curve(test, test_out),
        "adapted_train": full_curve(train, train_out),
        "labels_pretrained_test": label_accuracy(test, pre_out), "labels_adapted_test": label_accuracy(test, test_out),
        "labels_adapted_train": label_accuracy(train, train_out),
        "train_loss": [hist[0], hist[-1]], "train_seconds": time.monotonic() - t,
    }


def tasknet_strengths() -> tuple[list[float], float | None]:
    """Held-out full-curve mAP of the leave-one-out TaskNets, and the deployed TaskNet's."""
    loo, general = [], None
    p = Path("weights/r2snet_pretrained.json")
    if p.is_file():
        stages = json.loads(p.read_text()).get("stages", {})
        loo = [v[k] for s, v in stages.items() if s.startswith("loo_") for k in v if k.endswith("_map_full")]
    p = Path("weights/tasknet_general.json")
    if p.is_file():
        general = json.loads(p.read_text()).get("metrics", {}).get("results", {}).get("general", {}).get("map_full")
    return loo, general


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", nargs="*", default=None, help="environments (default: the 4 targets)")
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--k", type=int, default=30)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--lr", type=float, default=1e-3, help="adaptation learning rate (the R2SNet paper's 1e-3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tasknet", default="weights/tasknet_general.safetensors")
    ap.add_argument("--pretrained", default="weights/r2snet_pretrained.safetensors")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    tune_malloc()
    torch.set_num_threads(args.threads)
    tasknet = ProposalModel.from_weights(args.tasknet, top_k=args.k)
    pretrained = load_pretrained(args.pretrained)
    envs = args.env or list(TARGET_ENVIRONMENTS)
    per = {}
    for name in envs:
        per[name] = r = environment(name, args, tasknet, pretrained)
        print(f"{name}: TaskNet full {r['tasknet_test']:.1f} (train frames {r['tasknet_train']:.1f}); R2SNet adapted "
              + " ".join(f"{k} {v:.1f}" for k, v in r["adapted_test"].items())
              + f"; on its training frames soft {r['adapted_train']['soft']:.1f}; labels right TaskNet "
              f"{r['labels_adapted_test']['tasknet']:.1f} % / R2SNet {r['labels_adapted_test']['r2snet']:.1f} % "
              f"(train frames {r['labels_adapted_train']['r2snet']:.1f} %)  [{r['train_seconds']:.0f} s]", flush=True)
    mean = lambda f: float(np.mean([f(r) for r in per.values()]))  # noqa: E731
    print(f"\nmean over {len(per)} environments, full-curve mAP on the test shares:")
    print(f"  TaskNet                          {mean(lambda r: r['tasknet_test']):5.1f}")
    for stage in ("pretrained_test", "adapted_test", "adapted_train"):
        label = {"pretrained_test": "R2SNet pre-trained (not adapted)", "adapted_test": "R2SNet adapted",
                 "adapted_train": "R2SNet adapted, its own training frames"}[stage]
        print(f"  {label:<40} " + "  ".join(f"{k} {mean(lambda r, stage=stage, k=k: r[stage][k]):5.1f}" for k in RANKINGS))
    print(f"  TaskNet on the same training frames {mean(lambda r: r['tasknet_train']):5.1f}")
    print("label accuracy on door-overlapping proposals (IoU >= 0.5), test shares: TaskNet "
          f"{mean(lambda r: r['labels_adapted_test']['tasknet']):.1f} %, R2SNet pre-trained "
          f"{mean(lambda r: r['labels_pretrained_test']['r2snet']):.1f} %, adapted {mean(lambda r: r['labels_adapted_test']['r2snet']):.1f} % "
          f"(on its training frames {mean(lambda r: r['labels_adapted_train']['r2snet']):.1f} %)")
    loo, general = tasknet_strengths()
    if loo:
        print(f"leave-one-out TaskNets that made the pre-training proposals: held-out full-curve mAP "
              f"{min(loo):.1f}-{max(loo):.1f} (mean {np.mean(loo):.1f})"
              + (f"; deployed TaskNet on held-out general frames {general:.1f}" if general is not None else ""))
    if args.json:
        print(json.dumps({"environments": per, "loo_tasknets_map_full": loo, "tasknet_general_map_full": general}, indent=1))


if __name__ == "__main__":
    main()
