"""R2SNet pre-training pipeline (`fleet r2snet pretrain`), the R2SNet paper's Sec. IV-A on the
simulated general domain.

Stages (each writes its output atomically into the run directory and is skipped when that
output exists, so an interrupted run resumes where it stopped):

1. ``loo_<fold>``: for every fold of general segments (default: one segment per fold, the
   paper's leave-one-out; ``folds = n`` groups the segments round-robin into n folds to save
   TaskNet trainings), a TaskNet trained on all the OTHER segments (a small wall / CPU budget
   each, via ``fleet.pipelines.tasknet_train.train_on_segments``) produces the raw proposals of the
   held-out segments -> ``proposals_<segment>.npz`` (so R2SNet only learns from proposals on
   images of segments the TaskNet never saw).
2. ``bfnet``: BFNet pre-trained on the low-resolution door segmentation (L_seg) of all general
   images -> ``bfnet.safetensors``.
3. ``r2snet``: R2SNet trained with L_R2S on the combined proposals at k = 30 -> ``r2snet.safetensors``.
   CPU budget: BFNet is frozen in this pass and its feature maps cached (the R2SNet paper trains the
   whole model again; ``r2s_train_bfnet = true`` does that).
4. export: the weights to ``--out`` with a JSON beside them (command, seed, config, CPU and
   wall time of every stage).

``only`` runs a subset of the stages, so the BFNet stage (which needs no proposals) can run in
a second process beside the TaskNet trainings (``loo_folds`` splits the folds between
processes: on 2 cores, two 1-thread trainings side by side do more than one with 2 threads);
a final run without ``only`` skips what exists.

Deterministic for a given seed, except where a time budget stops a loop (the TaskNets'
``tasknet_minutes`` / ``tasknet_cpu_minutes``, ``bfnet_max_minutes`` and ``r2s_max_minutes``
when they are reached; the epochs actually run are recorded).

Imports: torch and the training modules load inside ``run_pretrain`` and its stages, because
``PretrainConfig`` builds `fleet r2snet`'s flags without them.
"""
from __future__ import annotations

import hashlib
import json
import os
import resource
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fleet.pipelines.tasknet_train import TRAIN_SEED, train_on_segments
from fleet.sim.dataset import general_samples
from fleet.sim.environment import GENERAL_SEGMENTS
from perception_common.config import check_types, require, setting
from perception_common.metrics import proposal_metrics

__all__ = ["STAGES", "PretrainConfig", "save_proposals", "load_proposals", "Stages", "make_folds",
           "run_pretrain", "command_line"]

STAGES = ("loo", "bfnet", "features", "r2snet")


@dataclass
class PretrainConfig:
    run_dir: str = setting("runs/r2snet_pretrain_v2", "folder of the stages' outputs (a rerun resumes from it)")
    out: str = setting("weights/r2snet_pretrained.safetensors", "where the pre-trained R2SNet is written")
    segments: tuple[str, ...] = setting((), "general-domain segments (empty: fleet.sim.environment.GENERAL_SEGMENTS)")
    n_per_segment: int = setting(1000, "general frames per segment (LOO TaskNet training and R2SNet data alike; = the TaskNet's)")
    seed: int = setting(0, "model initialisation, shuffling, TaskNet training seeds (seed + 1 + i)")
    workers: int = setting(2, "render processes")
    cache_dir: str | None = setting(None, "sim render cache (none: the sim's default)")
    threads: int = setting(1, "torch threads; see AdaptationConfig.threads for why 1")
    # leave-one-out TaskNets
    folds: int = setting(0, "0: one leave-out fold per segment (the R2SNet paper); n: segments grouped round-robin into n folds")
    tasknet_minutes: float = setting(14.0, "wall-clock cap per leave-out TaskNet")
    tasknet_cpu_minutes: float | None = setting(11.0, "CPU-time budget per leave-out TaskNet (reached first on a loaded machine)")
    tasknet_calib_per_segment: int = setting(100, "held-out calibration frames per training segment")
    proposals_top_k: int = setting(100, "proposals stored per image")
    # BFNet segmentation pre-training
    bfnet_epochs: int = setting(3, "BFNet segmentation pre-training epochs")
    bfnet_batch_size: int = setting(16, "BFNet images per batch")
    bfnet_lr: float = setting(1e-3, "BFNet learning rate")
    bfnet_max_minutes: float | None = setting(22.0, "wall-clock cap of the BFNet stage")
    # R2SNet pre-training
    k: int = setting(30, "TaskNet proposals per image R2SNet is trained on")
    r2s_epochs: int = setting(60, "R2SNet pre-training epochs")
    r2s_batch_size: int = setting(16, "R2SNet images per batch")
    r2s_lr: float = setting(1e-3, "R2SNet learning rate")
    r2s_flip: bool = setting(True, "mirrored features cost a second BFNet pass over every image")
    r2s_train_bfnet: bool = setting(False, "train BFNet too while training R2SNet (the whole model again)")
    r2s_max_minutes: float | None = setting(60.0, "wall-clock cap of the R2SNet training loop (60 epochs took 30 min here)")
    rescore_loss: str = setting("l1", 'rescore loss: "l1" (paper) or "over" (reference: only over-prediction penalised)')
    suppress_rule: str = setting("paper", 'suppress target: "paper" or "cover" (reference: a GT covers >= 50 % of the proposal)')
    pooling: str = setting("mean", 'masked pooling over a box: "mean" (reference) or "max" (paper)')
    image_size: tuple[int, int] = setting((120, 160), "BFNet input (see r2snet.model.R2SNetConfig)")

    only: tuple[str, ...] = setting((), "run only these stages, e.g. side by side (empty: all)", choices=STAGES)
    loo_folds: tuple[int, ...] = setting((), "run only these leave-out folds (0-based), e.g. two processes side by side")

    def __post_init__(self) -> None:
        check_types(self)
        self.segments = tuple(self.segments)
        self.only = tuple(self.only)
        self.loo_folds = tuple(int(i) for i in self.loo_folds)
        self.image_size = tuple(self.image_size)  # type: ignore[assignment]
        for name in ("n_per_segment", "workers", "threads", "tasknet_calib_per_segment", "proposals_top_k", "bfnet_epochs",
                     "bfnet_batch_size", "k", "r2s_epochs", "r2s_batch_size"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")
        require(self, "folds", self.folds >= 0, "must be >= 0")
        require(self, "segments", len(self.segments) != 1, "must name at least 2 segments (leave-one-out)")
        require(self, "image_size", len(self.image_size) == 2 and min(self.image_size) >= 1, "must be (height, width)")
        require(self, "rescore_loss", self.rescore_loss in ("l1", "over"), "must be l1 or over")
        require(self, "suppress_rule", self.suppress_rule in ("paper", "cover"), "must be paper or cover")
        require(self, "pooling", self.pooling in ("mean", "max"), "must be mean or max")


Log = Callable[[str], None]


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime + c.ru_utime + c.ru_stime


def _save_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _save_json(path: Path, doc: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def save_proposals(path: Path, ids: list[str], proposals: list[np.ndarray]) -> None:
    counts = np.asarray([len(p) for p in proposals], np.int64)
    flat = np.concatenate(proposals).astype(np.float32) if proposals else np.zeros((0, 7), np.float32)
    _save_npz(path, ids=np.asarray(json.dumps(ids)), counts=counts, proposals=flat)


def load_proposals(path: Path) -> tuple[list[str], list[np.ndarray]]:
    with np.load(path, allow_pickle=False) as z:
        ids = json.loads(str(z["ids"]))
        counts, flat = z["counts"], z["proposals"]
    out, a = [], 0
    for c in counts:
        out.append(flat[a:a + int(c)])
        a += int(c)
    return ids, out


class Stages:
    """Records per-stage wall / CPU seconds in ``run_dir/stages.json`` (kept across resumes)."""

    def __init__(self, run_dir: Path, log: Log):
        self.path = run_dir / "stages.json"
        self.log = log
        self.doc = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, name: str, output: Path) -> bool:
        if output.exists():
            self.log(f"[skip] {name}: {output} exists")
            return True
        return False

    def record(self, name: str, wall: float, cpu: float, extra: dict | None = None) -> None:
        if self.path.exists():  # another process may have recorded a stage meanwhile
            self.doc = {**json.loads(self.path.read_text()), **self.doc}
        self.doc[name] = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), **(extra or {})}
        _save_json(self.path, self.doc)
        self.log(f"[done] {name}: {wall:.0f} s wall, {cpu:.0f} s CPU")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _cached_features(path: Path, ordered, bf_path: Path, flip: bool, log: Log):
    """(IF, mirrored IF or None) from the features stage, if it matches these frames and BFNet."""
    if not path.exists():
        return None
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if json.loads(meta.get("ids", "[]")) != [s.image_id for s in ordered] or meta.get("bfnet_sha") != _sha(bf_path):
        log(f"    {path} is stale (other frames or BFNet): recomputing")
        return None
    t = load_file(str(path))
    if flip and "if_flip" not in t:
        return None
    log(f"    BFNet features from {path}")
    return t["if"], t.get("if_flip")


def make_folds(segments: tuple[str, ...], folds: int) -> list[tuple[str, ...]]:
    """Leave-out folds: one per segment (folds <= 0 or >= len), else round-robin groups."""
    if folds <= 0 or folds >= len(segments):
        return [(s,) for s in segments]
    return [tuple(segments[i::folds]) for i in range(folds)]


def _train_loo_tasknet(segments: tuple[str, ...], cfg: PretrainConfig, seed: int, log: Log):
    """A TaskNet trained on the general ``segments`` within ``tasknet_minutes`` and calibrated
    on held-out frames of them, by the project's TaskNet recipe
    (``fleet.pipelines.tasknet_train.train_on_segments``) -> ``ProposalModel``."""
    from cloud_tasknet.training import TaskNetTrainConfig

    pm = train_on_segments(segments, minutes=cfg.tasknet_minutes, seed=seed, n_per_segment=cfg.n_per_segment,
                           calib_per_segment=cfg.tasknet_calib_per_segment, threads=cfg.threads, cache_dir=cfg.cache_dir,
                           workers=cfg.workers, config=TaskNetTrainConfig(cpu_minutes=cfg.tasknet_cpu_minutes))
    cal = pm.metadata.get("calibration") or {}
    if cal:
        log(f"    calibration: scale {cal.get('scale', float('nan')):.2f} bias {cal.get('bias', float('nan')):.2f} "
            f"ECE {cal.get('ece_before', float('nan')):.3f} -> {cal.get('ece_after', float('nan')):.3f}")
    return pm


@dataclass
class _Run:
    """One invocation of the pipeline: its settings, the stages it runs and where they write."""
    cfg: PretrainConfig
    log: Log
    run_dir: Path
    stages: Stages
    to_run: set[str]
    segments: tuple[str, ...]
    folds: list[tuple[str, ...]]

    @property
    def bf_path(self) -> Path:
        return self.run_dir / "bfnet.safetensors"

    @property
    def feat_path(self) -> Path:
        return self.run_dir / "features.safetensors"

    @property
    def r2_path(self) -> Path:
        return self.run_dir / "r2snet.safetensors"

    def proposals_path(self, segment: str) -> Path:
        return self.run_dir / f"proposals_{segment}.npz"


def _open_run(cfg: PretrainConfig, log: Log) -> _Run:
    """The run directory and the stages to run, checked; a full run records its config."""
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    stages = Stages(run_dir, log)
    stages_to_run = set(cfg.only) or set(STAGES)
    segments = tuple(cfg.segments) or tuple(GENERAL_SEGMENTS)
    folds = make_folds(segments, cfg.folds)
    bad = [i for i in cfg.loo_folds if not 0 <= i < len(folds)]
    if bad:
        raise ValueError(f"loo_folds {bad} out of range: there are {len(folds)} folds (0..{len(folds) - 1})")
    if not cfg.only:
        _save_json(run_dir / "config.json", asdict(cfg))
    return _Run(cfg, log, run_dir, stages, stages_to_run, segments, folds)


def _render_general(run: _Run) -> dict[str, list]:
    """The general domain's frames -> {segment: its samples}."""
    cfg = run.cfg
    t, c = time.monotonic(), _cpu_seconds()
    # the held-out segment's frames are the TaskNet training frames of that segment (same seed,
    # same render cache): frames the leave-one-out TaskNet never saw
    samples = general_samples(cfg.n_per_segment, TRAIN_SEED, cfg.cache_dir, cfg.workers, run.segments)
    by_seg = {seg: [s for s in samples if s.meta.get("segment") == seg] for seg in run.segments}
    run.log(f"general domain: {len(samples)} frames in {len(run.segments)} segments ({time.monotonic() - t:.0f} s)")
    if "render" not in run.stages.doc and not cfg.only:
        run.stages.record("render", time.monotonic() - t, _cpu_seconds() - c, {"n_images": len(samples)})
    return by_seg


def _loo_fold(run: _Run, i: int, fold: tuple[str, ...], by_seg: dict[str, list]) -> None:
    """Stage 1 for one fold: a TaskNet trained without it -> the proposals of its segments."""
    from cloud_tasknet.weights import save_tasknet

    cfg, log = run.cfg, run.log
    name = "loo_" + "+".join(fold)
    outs = [run.proposals_path(seg) for seg in fold]
    if all(o.exists() for o in outs):
        log(f"[skip] {name}: proposals exist")
        return
    t, c = time.monotonic(), _cpu_seconds()
    others = tuple(o for o in run.segments if o not in fold)
    log(f"[{i + 1}/{len(run.folds)}] TaskNet without {'+'.join(fold)}: {len(others) * cfg.n_per_segment} frames, "
        f"{cfg.tasknet_minutes} min wall / {cfg.tasknet_cpu_minutes} min CPU")
    pm = _train_loo_tasknet(others, cfg, cfg.seed + 1 + i, log)
    save_tasknet(pm.model, run.run_dir / f"tasknet_{name}.safetensors", {"model_id": f"tasknet-{name}", "held_out": list(fold)})
    extra = {"train_info": pm.metadata.get("train", {}), "trained_on": list(others)}
    for seg, out in zip(fold, outs):
        held = by_seg[seg]
        props = pm.propose_topk([s.image for s in held], cfg.proposals_top_k)
        m = proposal_metrics(props, held)
        log(f"    on held-out {seg}: mAP {m['map']:.1f} (conf >= 0.75), {m['map_full']:.1f} (full curve)")
        save_proposals(out, [s.image_id for s in held], props)
        extra[f"{seg}_map"], extra[f"{seg}_map_full"] = m["map"], m["map_full"]
    run.stages.record(name, time.monotonic() - t, _cpu_seconds() - c, extra)


def _bfnet_stage(run: _Run, ordered: list, mcfg) -> None:
    """Stage 2: BFNet's segmentation pre-training (needs only the images: can run beside stage 1)."""
    import torch

    from r2snet.model import R2SNet, save_weights
    from r2snet.training import SegTrainConfig, build_data, train_bfnet_segmentation

    cfg = run.cfg
    seg_data = build_data(ordered, [np.zeros((0, 7), np.float32)] * len(ordered), 1, mcfg)
    t, c = time.monotonic(), _cpu_seconds()
    torch.manual_seed(cfg.seed)
    model = R2SNet(mcfg)
    max_s = None if cfg.bfnet_max_minutes is None else cfg.bfnet_max_minutes * 60
    hist = train_bfnet_segmentation(model.bfnet, seg_data, SegTrainConfig(epochs=cfg.bfnet_epochs, batch_size=cfg.bfnet_batch_size,
                                                                            lr=cfg.bfnet_lr, seed=cfg.seed, max_seconds=max_s), show_bar=True)
    run.log(f"    L_seg per epoch: {[round(h, 4) for h in hist]}")
    save_weights(model, run.bf_path, {"stage": "bfnet"})
    run.stages.record("bfnet", time.monotonic() - t, _cpu_seconds() - c, {"loss_per_epoch": hist})


def _features_stage(run: _Run, ordered: list, mcfg) -> None:
    """Stage 2b: BFNet's feature maps of every image (BFNet is frozen in stage 3): also runnable
    beside stage 1."""
    if not run.bf_path.exists():
        raise RuntimeError(f"the features stage needs {run.bf_path}: run the bfnet stage first")
    from safetensors.torch import save_file

    from r2snet.model import load_weights
    from r2snet.training import build_data, compute_features

    t, c = time.monotonic(), _cpu_seconds()
    img = build_data(ordered, [np.zeros((0, 7), np.float32)] * len(ordered), 1, mcfg).images
    bf_model = load_weights(run.bf_path)
    f = compute_features(bf_model.bfnet, img)
    tensors = {"if": f.contiguous()}
    if run.cfg.r2s_flip:
        tensors["if_flip"] = compute_features(bf_model.bfnet, img, flip=True).contiguous()
    feat_path = run.feat_path
    tmp = feat_path.with_name(feat_path.name + ".tmp")
    save_file(tensors, str(tmp), metadata={"ids": json.dumps([s.image_id for s in ordered]), "bfnet_sha": _sha(run.bf_path)})
    os.replace(tmp, feat_path)
    run.stages.record("features", time.monotonic() - t, _cpu_seconds() - c, {"n_images": len(ordered)})


def _r2snet_data(run: _Run, by_seg: dict[str, list], ordered: list, mcfg):
    """R2SNet's training data: every frame with its leave-one-out proposals at k."""
    from r2snet.training import build_data

    cfg = run.cfg
    missing = [seg for seg in run.segments if not run.proposals_path(seg).exists()]
    if missing or not run.bf_path.exists():
        raise RuntimeError(f"R2SNet stage needs the proposals of {missing} and {run.bf_path}: run the other stages first")
    proposals: list[np.ndarray] = []
    for seg in run.segments:
        ids, props = load_proposals(run.proposals_path(seg))
        if ids != [s.image_id for s in by_seg[seg]]:
            raise RuntimeError(f"{run.run_dir}/proposals_{seg}.npz does not match the rendered frames; delete the run dir")
        proposals += props
    data = build_data(ordered, proposals, cfg.k, mcfg, suppress_rule=cfg.suppress_rule)
    run.log(f"R2SNet data: {len(data)} images, k={cfg.k}, {int(data.suppress.sum())} object / {int(data.valid.sum())} proposals")
    return data


def _r2snet_stage(run: _Run, data, ordered: list) -> None:
    """Stage 3: R2SNet's pre-training on the combined leave-one-out proposals."""
    from r2snet.model import load_weights, save_weights
    from r2snet.training import R2STrainConfig, compute_features, train_r2snet

    cfg, log = run.cfg, run.log
    t, c = time.monotonic(), _cpu_seconds()
    model = load_weights(run.bf_path)
    tcfg = R2STrainConfig(epochs=cfg.r2s_epochs, batch_size=cfg.r2s_batch_size, lr=cfg.r2s_lr, flip=cfg.r2s_flip,
                          rescore_loss=cfg.rescore_loss, train_bfnet=cfg.r2s_train_bfnet, seed=cfg.seed,
                          max_seconds=None if cfg.r2s_max_minutes is None else cfg.r2s_max_minutes * 60)
    feats = None
    if not cfg.r2s_train_bfnet:
        feats = _cached_features(run.feat_path, ordered, run.bf_path, cfg.r2s_flip, log)
        if feats is None:
            log("    computing BFNet features")
            f = compute_features(model.bfnet, data.images)
            feats = (f, compute_features(model.bfnet, data.images, flip=True) if cfg.r2s_flip else None)
    hist = train_r2snet(model, data, tcfg, features=feats, show_bar=True)
    log(f"    L_R2S first / last epoch: {hist[0]:.4f} / {hist[-1]:.4f} ({len(hist)} epochs)")
    save_weights(model, run.r2_path, {"stage": "r2snet"})
    run.stages.record("r2snet", time.monotonic() - t, _cpu_seconds() - c, {"loss_first": hist[0], "loss_last": hist[-1],
                                                                             "epochs_run": len(hist), "loss_per_epoch": hist})


def _export(run: _Run, data, command: str, t_all: float) -> dict:
    """Stage 4: the weights to ``out`` with their metadata beside them -> the metadata."""
    import torch

    from r2snet.model import load_weights, parameter_summary, save_weights

    cfg, stages = run.cfg, run.stages
    model = load_weights(run.r2_path)
    total_cpu = sum(v.get("cpu_s", 0) for v in stages.doc.values())
    total_wall = sum(v.get("wall_s", 0) for v in stages.doc.values())
    meta = {"command": command, "seed": cfg.seed, "config": asdict(cfg), "segments": list(run.segments),
            "n_images": len(data), "frames_seed": TRAIN_SEED, "parameters": parameter_summary(model), "stages": stages.doc,
            "cpu_seconds": round(total_cpu, 1), "wall_seconds": round(total_wall, 1),
            "machine": f"{os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} threads",
            "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    out = Path(cfg.out)
    save_weights(model, out, {"command": command, "seed": cfg.seed, "cpu_seconds": total_cpu}, half=True)
    _save_json(out.with_suffix(".json"), meta)
    run.log(f"wrote {out} and {out.with_suffix('.json')} ({total_wall / 60:.1f} min wall, {total_cpu / 60:.1f} min CPU in all stages; "
            f"this invocation {time.monotonic() - t_all:.0f} s)")
    return meta


def run_pretrain(cfg: PretrainConfig, command: str = "", log: Log = print) -> dict:
    """Run (or resume) the pipeline; returns the metadata written beside the weights. Torch's
    threads and the allocator are the caller's to set (fleet/cli/r2snet.py does)."""
    from r2snet.model import R2SNetConfig

    run = _open_run(cfg, log)
    t_all = time.monotonic()
    by_seg = _render_general(run)
    mcfg = R2SNetConfig(pooling=cfg.pooling, image_size=cfg.image_size)
    # 1. leave-one-out TaskNets -> proposals of each held-out fold (a fold = one segment by default)
    if "loo" in run.to_run:
        for i, fold in enumerate(run.folds):
            if not cfg.loo_folds or i in cfg.loo_folds:
                _loo_fold(run, i, fold, by_seg)
    ordered = [s for seg in run.segments for s in by_seg[seg]]
    # 2. BFNet, then its feature maps (both need only the images: they can run beside stage 1)
    if "bfnet" in run.to_run and not run.stages.done("bfnet", run.bf_path):
        _bfnet_stage(run, ordered, mcfg)
    if "features" in run.to_run and not cfg.r2s_train_bfnet and not run.stages.done("features", run.feat_path):
        _features_stage(run, ordered, mcfg)
    if "r2snet" not in run.to_run:
        log(f"stages {sorted(run.to_run)} done")
        return {}
    # 3. R2SNet on the combined leave-one-out proposals, 4. export
    data = _r2snet_data(run, by_seg, ordered, mcfg)
    if not run.stages.done("r2snet", run.r2_path):
        _r2snet_stage(run, data, ordered)
    return _export(run, data, command, t_all)


def command_line() -> str:
    """The command as typed (``python -m fleet`` and the console script both read "fleet ...")."""
    if not sys.argv:
        return ""
    prog = Path(sys.argv[0]).name
    prog = "fleet" if prog in ("__main__.py", "fleet", "cli.py") else prog
    return " ".join([prog] + sys.argv[1:])
