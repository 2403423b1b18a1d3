"""The robot's refinement time on onnxruntime: the anchored adapter with its image branch
against the plain anchored adapter, in one run on the same frame (target: at most 1.5x).

Both adapters are built here with trained-looking weights (the timing does not depend on the
values; the image branch is the shipped default's start, the prior of
``AdaptationConfig.image_branch_prior``, with its zero last layers (class and door) given trained-looking values), exported with ``r2snet.export`` and run by the robot's ``OnnxRefiner`` (1 thread) on
one simulated frame with its TaskNet proposals. The two refiners alternate frame by frame, so a
load change on a shared machine hits both alike; the ratio of their medians is printed.

    .venv/bin/python benchmarks/bench_image_branch_onnx.py [--frames 200] [--k 30]
        [--prior weights/image_branch_prior.safetensors]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _figures import print_figures
from safetensors.torch import load_file, save

from cloud_tasknet.inference import ProposalModel
from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from r2snet.adaptation import AdaptationConfig
from r2snet.anchored import AnchoredHead, head_state
from r2snet.export import export_adapter
from r2snet.image_branch import ClassImageBranch, branch_from_state, branch_state
from robot_agent.onnx_refiner import load_onnx_refiner

ROOT = Path(__file__).resolve().parents[1]
TASKNET = ROOT / "weights" / "tasknet_general.safetensors"


def _trained_looking(module: torch.nn.Module) -> torch.nn.Module:
    for layer in (module.out, getattr(module, "door_out", None)):  # the head has no door output
        if layer is not None:
            torch.nn.init.normal_(layer.weight, std=0.3)
            torch.nn.init.normal_(layer.bias, std=0.3)
    return module.eval()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200, help="frames measured per refiner")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--k", type=int, default=30, help="the adapter's k (TaskNet proposals refined per frame)")
    p.add_argument("--prior", default=AdaptationConfig().image_branch_prior,
                   help="the image branch file the adapter starts from (none: a fresh branch)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    sample = render_frame(load_environment("house1"), 100_000)
    proposals = ProposalModel.from_weights(str(TASKNET)).propose_topk([sample.image], 100)[0]
    head = head_state(_trained_looking(AnchoredHead()), args.k, 0.2, 0.5)
    branch = branch_from_state(load_file(ROOT / args.prior)) if args.prior and args.prior != "none" else None
    adapters = {"anchored": head, "anchored_image": {**head, **branch_state(_trained_looking(branch or ClassImageBranch()))}}
    refiners = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, state in adapters.items():
            data = save(state)
            report = export_adapter(data, Path(tmp) / "x.onnx")
            refiners[name] = load_onnx_refiner(data, Path(report.path).read_bytes(), threads=1)
        ms = {name: [] for name in refiners}
        for i in range(args.warmup + args.frames):
            for name, r in refiners.items():
                t = time.perf_counter()
                r.detect(sample.image, proposals)
                if i >= args.warmup:
                    ms[name].append((time.perf_counter() - t) * 1000)
    med = {name: float(np.median(v)) for name, v in ms.items()}
    out = {"k": args.k, "frames": args.frames, "prior": args.prior if branch is not None else None, "ms_median": {n: round(v, 2) for n, v in med.items()},
           "ms_p95": {n: round(float(np.percentile(v, 95)), 2) for n, v in ms.items()},
           "ratio": round(med["anchored_image"] / med["anchored"], 3)}
    return print_figures(out, f"k={args.k}, {args.frames} frames each, alternating, onnxruntime 1 thread: "
                         f"anchored {med['anchored']:.2f} ms, anchored + image branch {med['anchored_image']:.2f} ms "
                         f"(median), ratio {out['ratio']:.2f} (target <= 1.5)", args.json)


if __name__ == "__main__":
    raise SystemExit(main())
