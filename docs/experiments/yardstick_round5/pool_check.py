"""The pool-only check of the image branch's door output (issue #24): on each environment's pool
(the yardstick's split: seed 0, 300 pool frames of 600), the branch's cross-validation
(``fit_branch``) with and without the door output; prints the out-of-fold TP@BFD of every
candidate, the out-of-fold door AP and class accuracy of the best class-only and the best
door candidate, and the choice. No test frame is read.

    OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python docs/experiments/yardstick_round5/pool_check.py \\
        e1_dark_corridor e2_wood_apartment --cache-dir runs/cache
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from cloud_tasknet.inference import ProposalModel
from fleet.experiments.yardstick import YardstickConfig, _prepare, _r2snet_inputs
from perception_common.yardstick import Scored
from r2snet.anchored import AnchoredTrainConfig, fit_anchored
from r2snet.image_branch_training import _out_of_fold, branch_config, build_branch_data, predict_branch
from r2snet.model import load_pretrained


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("envs", nargs="+")
    ap.add_argument("--cache-dir", default="runs/cache")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = YardstickConfig(envs=tuple(args.envs), cache_dir=args.cache_dir, workers=1)
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    pretrained = load_pretrained(cfg.pretrained)
    report = {}
    for env in args.envs:
        t = time.monotonic()
        run = _prepare(env, cfg, tasknet, print)
        run.test, run.test_props = run.pool[:1], run.pool_props[:1]  # pool only from here (no test frame is read)
        x = _r2snet_inputs(run, pretrained)
        head, _ = fit_anchored(x["a_pool"], AnchoredTrainConfig(seed=cfg.seed))
        bcfg = branch_config(cfg.image_branch_prior, seed=cfg.seed)
        bd = build_branch_data(x["a_pool"], x["pool_data"].images, head, bcfg.crop_hw, bcfg.context)
        rows = {"door rows": int((bd.valid & (bd.relabel > 0)).sum()),
                "door-term rows": int((bd.valid & ((bd.relabel > 0) | (bd.door_weight > 0))).sum())}
        t_cv = time.monotonic()
        oof = _out_of_fold(bd, bcfg)
        scored = {(e, door, d): Scored.of(predict_branch(res, bd, bcfg.nms_iou, d), bd.samples)
                  for (e, door), res in oof.items() for d in bcfg.decodings}
        cv = {c: s.tp_at_bfd_summary() for c, s in scored.items()}
        best = {door: max((c for c in cv if c[1] == door), key=lambda c: (round(cv[c], 6), -c[0], c[2] == "dual"))
                for door in (False, True) if any(c[1] == door for c in cv)}
        figs = {("door" if door else "class only"): {"candidate": f"{c[0]}/{c[2]}", "cv_tp_at_bfd": round(cv[c], 2),
                                                      "cv_door_ap": round(scored[c].door().map_full(), 2),
                                                      "cv_class_accuracy": round(scored[c].class_accuracy(), 2),
                                                      "cv_map_full": round(scored[c].map_full(), 2)}
                for door, c in best.items()}
        report[env] = {"rows": rows, "cv_tp_at_bfd": {f"{e}{'+door' if dr else ''}/{d}": round(v, 2) for (e, dr, d), v in cv.items()},
                       "best": figs, "cv_seconds": round(time.monotonic() - t_cv, 1), "seconds": round(time.monotonic() - t, 1)}
        print(env, json.dumps(report[env], indent=1), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
