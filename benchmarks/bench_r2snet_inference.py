"""R2SNet inference speed: one frame through BFNet + R2SNet heads + decoding + NMS at k = 30
and k = 100, on 2 CPU threads, and its ratio to the TaskNet's inference on the same frame; in
float32 and with BFNet in bfloat16 (``RefineConfig.precision``), plus how far bfloat16 moves
the detections on simulated frames.

    .venv/bin/python benchmarks/bench_r2snet_inference.py [--weights W] [--tasknet T] [--repeats 30] [--threads 2]

Prints median wall ms per frame and CPU ms per frame (CPU time is less sensitive to other load
on a shared machine; with 2 threads it is up to 2x the wall time). Random weights give the
same speed as trained ones; the frame is a simulated one if fleet.sim is available.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from cloud_tasknet.inference import ProposalModel
from cloud_tasknet.model import TaskNet
from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from perception_common.metrics import detection_metrics
from perception_common.runtime.malloc import tune_malloc
from r2snet.model import R2SNet, fuse_for_inference, load_weights, parameter_summary, preprocess
from r2snet.refine import R2SNetRefiner, RefineConfig, native_bfloat16, pad_proposals


def timeit(fn, repeats: int) -> tuple[float, float]:
    for _ in range(3):
        fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append((time.perf_counter() - w) * 1000)
        cpus.append((time.process_time() - c) * 1000)
    return statistics.median(walls), statistics.median(cpus)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="weights/r2snet_pretrained.safetensors")
    ap.add_argument("--tasknet", default="weights/tasknet_general.safetensors")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=25, help="frames per target environment for the bfloat16 agreement check")
    args = ap.parse_args()

    tune_malloc()
    torch.set_num_threads(args.threads)
    try:
        image = render_frame(load_environment("e1_dark_corridor"), 0).image
        frames = [render_frame(load_environment(e), 5000 + i) for e in
                  ("e1_dark_corridor", "e2_wood_apartment", "e3_glass_office", "e4_bright_hospital") for i in range(args.frames)]
    except Exception:
        image = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
        frames = []
    model = load_weights(args.weights) if Path(args.weights).is_file() else R2SNet()
    src = args.weights if Path(args.weights).is_file() else "random init"

    if Path(args.tasknet).is_file():
        tasknet, tsrc = ProposalModel.from_weights(args.tasknet, top_k=100), args.tasknet
    else:
        tasknet, tsrc = ProposalModel(TaskNet(), top_k=100), "random init"
    proposals = tasknet.propose_topk([image], 100)[0]
    print(f"R2SNet ({src}): {parameter_summary(model)['total'] / 1e6:.2f} M parameters; TaskNet ({tsrc}); "
          f"frame {image.shape[1]}x{image.shape[0]} (BFNet input {model.config.image_size[1]}x{model.config.image_size[0]}), {args.threads} threads, torch {torch.__version__}")
    t_wall, t_cpu = timeit(lambda: tasknet.propose_topk([image], 100), args.repeats)
    print(f"TaskNet proposals:                 {t_wall:7.1f} ms wall  {t_cpu:7.1f} ms CPU")
    x = preprocess([image], model.config)
    fused = fuse_for_inference(model)
    with torch.inference_mode():
        pre_wall, pre_cpu = timeit(lambda: preprocess([image], model.config), args.repeats)
        bf_wall, bf_cpu = timeit(lambda: model.eval().bfnet(x), args.repeats)
        fbf_wall, fbf_cpu = timeit(lambda: fused.bfnet(x), args.repeats)
        feats = fused.bfnet(x)
        fused_cl = fuse_for_inference(model)
        fused_cl.bfnet.to(memory_format=torch.channels_last)
        x_cl = x.contiguous(memory_format=torch.channels_last)
        cl_wall, cl_cpu = timeit(lambda: fused_cl.bfnet(x_cl), args.repeats)
        fused_bf = fuse_for_inference(model)
        fused_bf.bfnet.to(memory_format=torch.channels_last).to(torch.bfloat16)
        x_bf = x_cl.to(torch.bfloat16)
        bfl_wall, bfl_cpu = timeit(lambda: fused_bf.bfnet(x_bf), args.repeats)
        packed = {}  # what the R2SNetRefiner runs: the above with every convolution prepacked
        for precision, xin in (("float32", x_cl), ("bfloat16", x_bf)):
            r = R2SNetRefiner(model, RefineConfig(precision=precision))
            packed[precision] = (*timeit(lambda r=r, xin=xin: r.model.bfnet(xin), args.repeats), r.packed_layers)
    print(f"preprocess (resize, normalise):    {pre_wall:7.1f} ms wall  {pre_cpu:7.1f} ms CPU")
    print(f"BFNet only (IF 8x32x32):           {bf_wall:7.1f} ms wall  {bf_cpu:7.1f} ms CPU")
    print(f"BFNet, BN folded:                  {fbf_wall:7.1f} ms wall  {fbf_cpu:7.1f} ms CPU")
    print(f"BFNet, BN folded, channels-last:   {cl_wall:7.1f} ms wall  {cl_cpu:7.1f} ms CPU")
    print(f"BFNet, BN folded, channels-last, bfloat16: {bfl_wall:5.1f} ms wall  {bfl_cpu:7.1f} ms CPU   "
          f"(native bfloat16 on this CPU: {native_bfloat16()})")
    for precision, (w, c, n) in packed.items():
        print(f"BFNet as the R2SNetRefiner runs it, {precision:<8} ({n} convolutions prepacked): {w:5.1f} ms wall  {c:7.1f} ms CPU   "
              f"({cl_wall / w:.2f}x the channels-last float32 BFNet)")
    for k in (30, 100):
        p, _ = pad_proposals(proposals, k)
        pt = torch.from_numpy(p)[None]
        with torch.inference_mode():
            h_wall, h_cpu = timeit(lambda pt=pt: fused.forward_features(feats, pt), args.repeats)
        print(f"k={k:<3} heads only:                  {h_wall:7.1f} ms wall  {h_cpu:7.1f} ms CPU")
        for precision in ("float32", "bfloat16"):
            r = R2SNetRefiner(model, RefineConfig(k=k, precision=precision))
            wall, cpu = timeit(lambda r=r: r.refine(image, proposals), args.repeats)
            print(f"k={k:<3} full refine (BFNet+R2SNet+NMS), {precision:<8}: {wall:7.1f} ms wall  {cpu:7.1f} ms CPU   "
                  f"= {wall / t_wall:.2f}x the TaskNet's wall time (target <= 20 ms at k=100: "
                  f"{'met' if k == 100 and wall <= 20 else ('NOT met' if k == 100 else '-')})")
    if frames:
        agreement(model, tasknet, frames)


def agreement(model, tasknet, frames) -> None:
    """bfloat16 against float32 refinement on the same frames: identical detections, largest
    score change, and the mAP of both (R2SNet weights as given: not adapted to these frames)."""
    props = [tasknet.propose_topk([f.image], 100)[0] for f in frames]
    dets = {}
    for precision in ("float32", "bfloat16"):
        r = R2SNetRefiner(model, RefineConfig(k=30, precision=precision, confidence="expected"))
        dets[precision] = [r.detect(f.image, p) for f, p in zip(frames, props)]
    same, worst = 0, 0.0
    for a, b in zip(dets["float32"], dets["bfloat16"]):
        if len(a[1]) == len(b[1]) and np.array_equal(a[2], b[2]) and np.allclose(a[0], b[0]):
            same += 1
            worst = max(worst, float(np.abs(a[1] - b[1]).max(initial=0.0)))
    print(f"bfloat16 vs float32 on {len(frames)} frames of the 4 target environments (k=30, expected-IoU scores):")
    print(f"  identical boxes and labels on {same}/{len(frames)} frames; largest score change there {worst:.4f}")
    for precision, d in dets.items():
        m = detection_metrics(d, frames, conf_threshold=0.5, nms_iou=None)
        print(f"  {precision:<8} mAP {m['map']:5.1f} (full curve {m['map_full']:5.1f})")

if __name__ == "__main__":
    main()
