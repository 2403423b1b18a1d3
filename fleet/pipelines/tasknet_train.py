"""Training and evaluating the built-in TaskNet on the simulated general domain.

- ``train_on_segments(segments, ...)``: render (or load from the cache) general frames of the
  given segments, train a TaskNet within a time budget, calibrate its confidence on held-out
  frames of the same segments. The R2SNet pre-training pipeline calls it for the
  leave-one-out TaskNets (all segments but one, a smaller budget).
- ``evaluate_tasknet(model, envs, n)``: the R2SNet paper's metrics on held-out general frames and on
  each target environment.
- ``fleet tasknet train`` / ``fleet tasknet eval``: the CLI verbs (``register_train`` /
  ``register_eval``).

Frame sets (``fleet.sim.dataset`` seeds; frame i of seed s is the same on every machine):
training frames use ``TRAIN_SEED``, calibration frames ``CALIB_SEED``, test frames
``TEST_SEED``, so the three never share a frame.

Imports: torch and the TaskNet modules load inside the functions, because `fleet tasknet`'s flag
parser imports this module for every verb.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from fleet.sim.environment import GENERAL_SEGMENTS, TARGET_ENVIRONMENTS, EnvironmentSpecError, load_environment
from perception_common.config import load_config
from perception_common.weights_path import resolve_weights

__all__ = ["TRAIN_SEED", "CALIB_SEED", "TEST_SEED", "DEFAULT_WEIGHTS", "GeneralTrainingConfig",
           "train_on_segments", "proposal_recall", "evaluate_tasknet", "format_results", "register_train",
           "register_eval"]

TRAIN_SEED = 1
CALIB_SEED = 2
TEST_SEED = 3
DEFAULT_WEIGHTS = "weights/tasknet_general.safetensors"


@dataclass
class GeneralTrainingConfig:
    """Data and output of ``fleet tasknet train``; TaskNetTrainConfig fields may sit in the
    same config file (they are split off by name)."""

    segments: tuple = ()  # empty = fleet.sim.environment.GENERAL_SEGMENTS
    n_per_segment: int = 1000  # training frames per segment
    calib_per_segment: int = 100  # held-out calibration frames per segment
    cache_dir: str | None = None  # fleet.sim cache (None: $FLEET_SIM_CACHE or ~/.cache/door_fleet/sim)
    workers: int = 2  # rendering processes
    calibrate: bool = True
    out: str = DEFAULT_WEIGHTS


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def train_on_segments(segments, minutes: float = 13.0, seed: int = 0, n_per_segment: int = 1000,
                      calib_per_segment: int = 100, threads: int = 2, cache_dir: str | None = None,
                      workers: int = 2, config=None, progress=None, show_bar: bool = True, calibrate: bool = True):
    """Train (and calibrate) a TaskNet on general-domain ``segments`` -> ``ProposalModel``.

    ``config``: a ``TaskNetTrainConfig`` (its minutes / seed / threads are replaced by the
    arguments). ``progress(fraction, message)`` is called during training. The returned
    model's ``metadata`` holds ``train`` (steps, seconds, ...), ``calibration``, ``segments``,
    ``n_train``, ``seed``, ``train_config``."""
    from cloud_tasknet.inference import ProposalModel
    from cloud_tasknet.training import TaskNetTrainConfig, train_tasknet
    from cloud_tasknet.training import calibrate as fit_calibration
    from fleet.sim.dataset import general_samples

    segments = tuple(segments)
    if not segments:
        raise ValueError("train_on_segments needs at least one segment")
    cfg = dataclasses.replace(config or TaskNetTrainConfig(), minutes=float(minutes), seed=int(seed), threads=int(threads))
    t0 = time.monotonic()
    train = general_samples(n_per_segment, TRAIN_SEED, cache_dir, workers, segments=segments)
    calib = general_samples(calib_per_segment, CALIB_SEED, cache_dir, workers, segments=segments) if calibrate else []
    data_seconds = time.monotonic() - t0
    cpu0 = time.process_time()
    model = train_tasknet(train, cfg, progress=progress, show_bar=show_bar)
    info = dict(model.train_info)
    info["cpu_seconds"] = time.process_time() - cpu0
    calib_info = fit_calibration(model, calib) if calibrate else None
    meta = {
        "segments": list(segments), "n_train": len(train), "n_calibration": len(calib), "seed": cfg.seed,
        "data_seconds": data_seconds, "train": info, "calibration": calib_info,
        "train_config": dataclasses.asdict(cfg), "train_seed": TRAIN_SEED, "calib_seed": CALIB_SEED,
    }
    return ProposalModel(model, model_id="tasknet", model_version="unsaved", metadata=meta)


# ------------------------------------------------------------------------ evaluation
def proposal_recall(proposals, samples, k: int) -> float:
    """Percent of non-difficult GT doors with some top-``k`` raw proposal at IoU >= 0.5
    (what a refinement stage can reach at most)."""
    from perception_common.boxes import pairwise_iou
    from perception_common.metrics import detections_from_proposals

    hit = total = 0
    for p, s in zip(proposals, samples):
        g = s.boxes[~s.difficult]
        total += len(g)
        if len(g) and len(p):
            boxes, _, _ = detections_from_proposals(p[:k], s.width, s.height)
            hit += int((pairwise_iou(g, boxes).max(1) >= 0.5).sum())
    return 100.0 * hit / total if total else float("nan")


def evaluate_tasknet(model, envs, n: int = 500, cache_dir: str | None = None, workers: int = 2,
                     conf_threshold: float = 0.75, seed: int = TEST_SEED, progress=None) -> dict:
    """``model``: a ProposalModel (or anything with ``propose``). ``envs``: names; "general"
    means held-out frames of every general segment (n split evenly across them), any other
    name a fleet.sim environment. -> {env: {map, map_full, ap_*, tp, fp, bfd, n_gt, n_images,
    recall_top30, recall_top300, ms_per_image}}."""
    from fleet.sim.dataset import general_samples, load_or_render
    from perception_common.metrics import proposal_metrics

    out = {}
    for env in envs:
        if env == "general":
            per = max(1, n // len(GENERAL_SEGMENTS))
            samples = general_samples(per, seed, cache_dir, workers)
        else:
            samples = load_or_render(env, n, seed, cache_dir, workers)
        t = time.perf_counter()
        props = model.propose([s.image for s in samples])
        ms = (time.perf_counter() - t) * 1000 / max(len(samples), 1)
        m = proposal_metrics(props, samples, conf_threshold=conf_threshold)
        m["recall_top30"] = proposal_recall(props, samples, 30)
        m["recall_top300"] = proposal_recall(props, samples, 300)
        m["ms_per_image"] = ms
        out[env] = m
        if progress is not None:
            progress(env, m)
    return out


def format_results(results: dict) -> str:
    head = f"{'environment':<22}{'mAP full':>9}{'mAP@.75':>9}{'TP %':>7}{'FP %':>7}{'BFD %':>7}{'rec@30':>8}{'rec@300':>8}{'doors':>7}{'imgs':>6}"
    lines = [head, "-" * len(head)]
    for env, m in results.items():
        lines.append(f"{env:<22}{m['map_full']:>9.1f}{m['map']:>9.1f}{m['tp']:>7.1f}{m['fp']:>7.1f}{m['bfd']:>7.1f}"
                     f"{m['recall_top30']:>8.1f}{m['recall_top300']:>8.1f}{m['n_gt']:>7d}{m['n_images']:>6d}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------- CLI
def _split_config(path: str | None) -> tuple[dict, dict]:
    """A config file -> (GeneralTrainingConfig values, TaskNetTrainConfig values)."""
    from cloud_tasknet.training import TaskNetTrainConfig

    if path is None:
        return {}, {}
    p = Path(path)
    try:
        text = p.read_text()
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (OSError, ValueError) as e:
        raise ValueError(f"{p}: cannot read config ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: a config file must hold one object/table")
    gen_names = {f.name for f in dataclasses.fields(GeneralTrainingConfig)}
    train_names = {f.name for f in dataclasses.fields(TaskNetTrainConfig)}
    unknown = sorted(set(data) - gen_names - train_names)
    if unknown:
        raise ValueError(f"{p}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(sorted(gen_names | train_names))}")
    return {k: v for k, v in data.items() if k in gen_names}, {k: v for k, v in data.items() if k in train_names}


def register_train(parser: argparse.ArgumentParser) -> None:
    parser.description = "Train the built-in TaskNet on the simulated general domain (time budget, not epochs)."
    parser.add_argument("--config", help="JSON/TOML file with GeneralTrainingConfig and TaskNetTrainConfig fields")
    parser.add_argument("--minutes", type=float, help="training budget in minutes (default 13)")
    parser.add_argument("--cpu-minutes", type=float, help="also stop when the process has used this much CPU time (all threads)")
    parser.add_argument("--max-steps", type=int, help="train exactly this many steps instead (deterministic)")
    parser.add_argument("--seed", type=int, help="training seed (default 0)")
    parser.add_argument("--init-weights", help="continue from these TaskNet weights with a fresh schedule (second stage)")
    parser.add_argument("--out", help=f"weights path (default {DEFAULT_WEIGHTS}); a .json is written beside it")
    parser.add_argument("--segments", nargs="+", help="general segments to train on (default all)")
    parser.add_argument("--n-per-segment", type=int, help="training frames per segment (default 1000)")
    parser.add_argument("--calib-per-segment", type=int, help="calibration frames per segment (default 100)")
    parser.add_argument("--threads", type=int, help="torch threads (default 2)")
    parser.add_argument("--workers", type=int, help="rendering processes (default 2)")
    parser.add_argument("--cache-dir", help="fleet.sim frame cache")
    parser.add_argument("--no-calibrate", action="store_true", help="skip the confidence calibration")
    parser.add_argument("--eval-n", type=int, default=0, help="after training, evaluate on N frames per environment and store the metrics")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    # passive OpenMP waits: on shared cores, spinning threads of a 2-thread pool slow each other badly
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from cloud_tasknet.training import TaskNetTrainConfig
    from cloud_tasknet.weights import save_tasknet

    try:
        gen_vals, train_vals = _split_config(args.config)
        gen = load_config(GeneralTrainingConfig, None, {**gen_vals, **{
            "segments": tuple(args.segments) if args.segments else None, "n_per_segment": args.n_per_segment,
            "calib_per_segment": args.calib_per_segment, "cache_dir": args.cache_dir, "workers": args.workers,
            "out": args.out, "calibrate": False if args.no_calibrate else None}})
        tcfg = load_config(TaskNetTrainConfig, None, {**train_vals, **{
            "minutes": args.minutes, "cpu_minutes": args.cpu_minutes, "max_steps": args.max_steps, "seed": args.seed, "threads": args.threads,
            "init_weights": args.init_weights}})
        segments = tuple(gen.segments) or GENERAL_SEGMENTS
        unknown = sorted(set(segments) - set(GENERAL_SEGMENTS))
        if unknown:
            raise ValueError(f"unknown general segment(s) {', '.join(unknown)}; known: {', '.join(GENERAL_SEGMENTS)}")
    except (ValueError, TypeError) as e:
        print(f"fleet tasknet train: {e}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(max(1, int(tcfg.threads)))
    _log(f"training TaskNet on {', '.join(segments)}: {gen.n_per_segment} frames each, "
         f"{tcfg.max_steps or tcfg.minutes} {'steps' if tcfg.max_steps else 'min'}, seed {tcfg.seed}, {tcfg.threads} threads")
    pm = train_on_segments(segments, tcfg.minutes, tcfg.seed, gen.n_per_segment, gen.calib_per_segment, tcfg.threads,
                           gen.cache_dir, gen.workers, tcfg, show_bar=not args.no_progress, calibrate=gen.calibrate)
    meta = dict(pm.metadata)
    tr = meta["train"]
    _log(f"trained {tr['steps']} steps ({tr['epochs']:.1f} epochs, {tr['images_per_second']:.1f} img/s) in "
         f"{tr['train_seconds']:.0f} s wall, {tr['cpu_seconds']:.0f} s CPU; final loss {tr['final_loss']:.3f}")
    if meta["calibration"]:
        c = meta["calibration"]
        _log(f"calibration: scale {c['scale']:.3f} bias {c['bias']:.3f}; ECE {c['ece_before']:.3f} -> {c['ece_after']:.3f}")
    meta["command"] = "fleet tasknet " + " ".join(sys.argv[sys.argv.index("train"):] if "train" in sys.argv else ["train"])
    if args.eval_n:
        results = evaluate_tasknet(pm, ("general",) + tuple(TARGET_ENVIRONMENTS), args.eval_n, gen.cache_dir, gen.workers)
        print(format_results(results))
        meta["metrics"] = {"n_per_environment": args.eval_n, "test_seed": TEST_SEED, "results": results}
    w, j = save_tasknet(pm.model, gen.out, meta)
    print(f"wrote {w} and {j}")
    return 0


def register_eval(parser: argparse.ArgumentParser) -> None:
    parser.description = "mAP (full curve and at conf >= 0.75 after NMS 0.5), TP / FP / BFD of a TaskNet."
    parser.add_argument("--weights", default=DEFAULT_WEIGHTS, help=f"TaskNet weights (default {DEFAULT_WEIGHTS})")
    parser.add_argument("--envs", nargs="+", help="environments (default: general and every target); 'general' = held-out general frames")
    parser.add_argument("--n", type=int, default=500, help="test frames per environment (default 500)")
    parser.add_argument("--threshold", type=float, default=0.75, help="confidence threshold (default 0.75, the R2SNet paper's)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2, help="rendering processes")
    parser.add_argument("--cache-dir", help="fleet.sim frame cache")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON")
    parser.add_argument("--store", action="store_true", help="also write the metrics into the weights' JSON metadata")
    parser.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from cloud_tasknet.inference import ProposalModel
    from cloud_tasknet.weights import WeightsError, metadata_path, read_metadata

    if args.n < 1:
        print("fleet tasknet eval: --n must be >= 1", file=sys.stderr)
        return 2
    envs = tuple(args.envs) if args.envs else ("general",) + tuple(TARGET_ENVIRONMENTS)
    for e in envs:
        if e != "general":
            try:
                load_environment(e)
            except (EnvironmentSpecError, OSError, ValueError) as err:
                print(f"fleet tasknet eval: {err}", file=sys.stderr)
                return 2
    try:
        import torch

        torch.set_num_threads(args.threads)
        pm = ProposalModel.from_weights(args.weights)
    except WeightsError as e:
        print(f"fleet tasknet eval: {e}", file=sys.stderr)
        return 3 if "no such" in str(e) else 2
    results = evaluate_tasknet(pm, envs, args.n, args.cache_dir, args.workers, args.threshold,
                               progress=None if args.json else (lambda env, m: _log(f"  {env}: mAP {m['map_full']:.1f} full, {m['map']:.1f} at {args.threshold}")))
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(f"TaskNet {pm.model_id} {pm.model_version} ({resolve_weights(args.weights)}); NMS 0.5, threshold {args.threshold}, {args.n} frames per environment")
        print(format_results(results))
    if args.store:
        meta = read_metadata(args.weights)
        meta["metrics"] = {"n_per_environment": args.n, "test_seed": TEST_SEED, "conf_threshold": args.threshold, "results": results}
        mp = metadata_path(args.weights)
        tmp = mp.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, mp)
    return 0
