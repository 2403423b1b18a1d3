"""Adaptation time and gain: `r2snet.adaptation.adapt` on one simulated target environment with
240 training images at k = 30 (plus a 25 % held-out share): the anchored adapter, the same
with its image branch (``image``, method anchored_image, the default), the R2SNet paper's R2SNet adaptation with BFNet frozen (``fast``), and with ``--full`` the R2SNet paper's full
recipe (BFNet fine-tuned except stem and first stage; ~15 min on 2 cores).

    .venv/bin/python benchmarks/bench_adaptation.py [--env e1_dark_corridor] [--n 320]
        [--tasknet weights/tasknet_general.safetensors] [--pretrained weights/r2snet_pretrained.safetensors]
        [--full] [--full-epochs 60] [--skip-image] [--skip-fast] [--threads 2] [--json]

Prints wall seconds (target <= 180 s on 2 cores), CPU seconds, the held-out full-curve mAP of
the TaskNet, the recalibrated TaskNet and each adapter (with the adapter's paired difference
to the recalibrated TaskNet and its interval), and with ``--full`` the ratio of the fast
path's full-curve gain to the full recipe's.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import torch

from cloud_tasknet.inference import ProposalModel
from fleet.sim.dataset import load_or_render
from perception_common.runtime.malloc import tune_malloc
from r2snet.adaptation import AdaptationConfig, adapt


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="e1_dark_corridor")
    ap.add_argument("--n", type=int, default=320, help="frames (75 %% train, 25 %% held out)")
    ap.add_argument("--k", type=int, default=30)
    ap.add_argument("--tasknet", default="weights/tasknet_general.safetensors")
    ap.add_argument("--pretrained", default="weights/r2snet_pretrained.safetensors")
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--full-epochs", type=int, default=60)
    ap.add_argument("--full", action="store_true", help="also the R2SNet paper's full recipe (slow)")
    ap.add_argument("--skip-fast", action="store_true", help="skip the R2SNet paper's frozen-BFNet adaptation")
    ap.add_argument("--skip-image", action="store_true", help="skip the anchored adapter with its image branch")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()


    tune_malloc()
    torch.set_num_threads(args.threads)
    samples = load_or_render(args.env, args.n, args.seed, workers=2)
    tasknet = ProposalModel.from_weights(args.tasknet, top_k=max(100, args.k))
    fn = lambda imgs: tasknet.propose_topk(imgs, max(100, args.k))  # noqa: E731
    runs = {}
    # ``image`` is the shipped default: AdaptationConfig's method and image-branch prior
    variants = [("anchored", AdaptationConfig(method="anchored", k=args.k, threads=args.threads, seed=args.seed))]
    if not args.skip_image:
        variants.append(("image", AdaptationConfig(method="anchored_image", k=args.k, threads=args.threads, seed=args.seed)))
    if not args.skip_fast:
        variants.append(("fast", AdaptationConfig(method="r2snet", k=args.k, epochs=args.epochs, threads=args.threads, seed=args.seed)))
    if args.full:
        variants.append(("full", AdaptationConfig(method="r2snet", k=args.k, epochs=args.full_epochs, train_bfnet=True,
                                                  threads=args.threads, seed=args.seed)))
    for name, cfg in variants:
        c0, w0 = cpu_s(), time.perf_counter()
        res = adapt(samples, fn, cfg, pretrained=args.pretrained)
        wall, cpu = time.perf_counter() - w0, cpu_s() - c0
        m = res.metrics
        runs[name] = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "timings": {k: round(v, 1) for k, v in res.timings.items()},
                      "epochs": cfg.epochs, "train_bfnet": cfg.train_bfnet,
                      "image_branch_prior": cfg.image_branch_prior if cfg.method == "anchored_image" else None, "n_train": m["n_train"], "n_test": m["n_test"],
                      **{side: {k: round(m[side][k], 2) for k in ("map", "map_full", "tp", "fp", "bfd")}
                         for side in ("tasknet", "recalibrated", "adapted")},
                      "vs_recal": [round(m["adapted"][k], 2) for k in ("vs_recal", "vs_recal_lo", "vs_recal_hi")],
                      "tp_at_bfd": {side: round(float(res.heldout[side][0].tp_at_bfd_summary()), 2) for side in ("recalibrated", "adapted")}}
        r = runs[name]
        out = sys.stderr if args.json else sys.stdout
        print(f"{name:>8}: {r['wall_s']:7.1f} s wall {r['cpu_s']:7.1f} s CPU  ({r['n_train']} train / {r['n_test']} held out, "
              f"method {cfg.method}, train_bfnet={cfg.train_bfnet}) phases {r['timings']}", file=out)
        print(f"          full-curve mAP: TaskNet {r['tasknet']['map_full']:.1f}, recalibrated {r['recalibrated']['map_full']:.1f}, "
              f"adapted {r['adapted']['map_full']:.1f} (vs recalibrated {r['vs_recal'][0]:+.1f} "
              f"[{r['vs_recal'][1]:+.1f}, {r['vs_recal'][2]:+.1f}]); BFD at the operating point: recalibrated "
              f"{r['recalibrated']['bfd']:.1f}, adapted {r['adapted']['bfd']:.1f}; TP@BFD: recalibrated "
              f"{r['tp_at_bfd']['recalibrated']:.1f}, adapted {r['tp_at_bfd']['adapted']:.1f}", file=out)
    if "full" in runs and "fast" in runs:
        for key in ("map", "map_full"):
            g_fast = runs["fast"]["adapted"][key] - runs["fast"]["recalibrated"][key]
            g_full = runs["full"]["adapted"][key] - runs["full"]["recalibrated"][key]
            runs[f"gain_ratio_{key}"] = round(g_fast / g_full, 3) if g_full else None
            print(f"gain ({key}): fast {g_fast:+.1f} vs full {g_full:+.1f} -> ratio {runs[f'gain_ratio_{key}']}; "
                  f"time ratio fast/full {runs['fast']['wall_s'] / runs['full']['wall_s']:.3f}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps({"env": args.env, "n": args.n, "k": args.k, "threads": args.threads, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
