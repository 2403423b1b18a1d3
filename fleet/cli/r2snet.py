"""`fleet r2snet pretrain|adapt|export|info`.

- ``pretrain``: the leave-one-out pre-training pipeline (fleet/pipelines/r2snet_pretrain.py), resumable.
- ``adapt``: adapt the pre-trained R2SNet to a labelled folder (COCO, Roboflow COCO, Pascal VOC,
  YOLO / Ultralytics data.yaml: the layouts of ``perception_common.sample_formats``) with an
  in-process TaskNet and write the adapter (safetensors + JSON with the held-out metrics).
- ``export``: an adapter as ONNX for the robot's onnxruntime refiner (r2snet/export.py), checked
  against torch (the largest absolute difference is printed); a recalibrated TaskNet adapter,
  which has no network, is written as JSON settings.
- ``info``: parameter counts of the model, or the metadata of a weights / adapter file.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleet.cli.config_flags import config_or_usage_error
from perception_common.config import add_config_flags, config_from_args
from perception_common.runtime.malloc import tune_malloc
from perception_common.weights_path import resolve_weights

__all__ = ["register"]


def register(parser: argparse.ArgumentParser) -> None:
    from fleet.pipelines.r2snet_pretrain import PretrainConfig
    from r2snet.adaptation import AdaptationConfig

    verbs = parser.add_subparsers(dest="verb", metavar="VERB")
    p = verbs.add_parser("pretrain", help="leave-one-out TaskNets -> BFNet segmentation -> R2SNet (resumable)")
    add_config_flags(p, PretrainConfig)
    p.set_defaults(func=_pretrain)

    a = verbs.add_parser("adapt", help="adapt R2SNet to a labelled COCO / VOC / YOLO folder, write an adapter file")
    a.add_argument("data", help="labelled folder: COCO (annotations.json or a Roboflow export), Pascal VOC, "
                                "YOLO (labels/ or an Ultralytics data.yaml), or a COCO JSON path")
    a.add_argument("--format", dest="data_format", default="auto", choices=["auto", "coco", "voc", "yolo"],
                   help="layout of DATA (default: detected from the folder)")
    a.add_argument("--tasknet", default="weights/tasknet_general.safetensors", help="TaskNet weights (in-process)")
    a.add_argument("--pretrained", default=None, help="R2SNet weights (default weights/r2snet_pretrained.safetensors)")
    a.add_argument("--out", required=True, help="adapter file to write (.safetensors; a .json lands beside it)")
    add_config_flags(a, AdaptationConfig)
    a.set_defaults(func=_adapt)

    e = verbs.add_parser("export", help="write an adapter as ONNX (dynamic k), checked against torch")
    e.add_argument("adapter", help="adapter file (.safetensors)")
    e.add_argument("--out", required=True, help="ONNX file to write (a recalibrated TaskNet adapter: .json beside it)")
    e.add_argument("--pretrained", default=None, help="R2SNet weights the adapter builds on (default weights/r2snet_pretrained.safetensors)")
    e.set_defaults(func=_export)

    i = verbs.add_parser("info", help="parameter counts, or the metadata of a weights file")
    i.add_argument("path", nargs="?", help="an R2SNet weights or adapter file")
    i.set_defaults(func=_info)


def _pretrain(args: argparse.Namespace) -> int:
    from fleet.pipelines.r2snet_pretrain import PretrainConfig, command_line, run_pretrain

    cfg = config_or_usage_error(PretrainConfig, args)
    import torch

    from perception_common.runtime.malloc import tune_malloc

    tune_malloc()  # process-wide settings belong to the entry point, not to run_pretrain
    torch.set_num_threads(cfg.threads)
    try:
        run_pretrain(cfg, command=command_line())
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def _adapt(args: argparse.Namespace) -> int:
    from cloud_tasknet.inference import ProposalModel
    from perception_common.sample_formats import read_samples
    from perception_common.samples import SampleError
    from r2snet.adaptation import AdaptationConfig, adapt, result_summary, save_adapter

    try:
        cfg = config_from_args(AdaptationConfig, args)
        try:
            samples = read_samples(args.data, args.data_format)
        except SampleError as e:  # messages name files relative to the folder: say which folder
            raise SampleError(f"{args.data}: {e}") from None
        if not resolve_weights(args.tasknet).is_file():
            raise FileNotFoundError(f"TaskNet weights not found: {args.tasknet}")
        tasknet = ProposalModel.from_weights(args.tasknet)
    except (ValueError, OSError, SampleError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    tune_malloc()
    if cfg.threads is not None:
        import torch

        torch.set_num_threads(int(cfg.threads))
    bar = tqdm(total=100, desc="adapt", unit="%")

    def progress(f: float, msg: str) -> None:
        bar.n = int(f * 100)
        bar.set_postfix_str(msg[:60])
        bar.refresh()

    try:
        res = adapt(samples, lambda imgs: tasknet.propose_topk(imgs, max(cfg.k, 100)), cfg, progress, pretrained=args.pretrained)
    except (FileNotFoundError, ValueError) as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    bar.close()
    summary = result_summary(res)
    save_adapter(res.state_dict, args.out, {"tasknet": args.tasknet, **summary})
    print(json.dumps({"out": args.out, "seconds": round(res.seconds, 1), "metrics": res.metrics}, indent=2, default=str))
    return 0


def _export(args: argparse.Namespace) -> int:
    from r2snet.export import main

    if not Path(args.adapter).is_file():
        print(f"error: {args.adapter}: no such adapter file", file=sys.stderr)
        return 2
    argv = [args.adapter, args.out] + (["--pretrained", args.pretrained] if args.pretrained else [])
    return main(argv)


def _info(args: argparse.Namespace) -> int:
    from r2snet.model import R2SNet, parameter_summary, read_metadata

    if args.path:
        try:
            meta = read_metadata(args.path)
        except Exception as e:
            print(f"error: {args.path}: {e}", file=sys.stderr)
            return 2
        print(json.dumps(meta, indent=2))
        return 0
    print(json.dumps(parameter_summary(R2SNet()), indent=2))
    return 0
