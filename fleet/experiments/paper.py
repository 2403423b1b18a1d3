"""The R2SNet paper's experiments on simulated target environments (`fleet experiments run`).

Protocol (paper Sec. IV): per environment, a seeded 75 / 25 split; the 25 % test share is
fixed, R2SNet is adapted from the pre-trained weights with 25, 50 or 75 % of the environment's
data (nested subsets of the 75 % pool) and compared with the general TaskNet on the test share.

- Table I: TaskNet vs R2S^30_{25, 50, 75}.
- Fig. 4: R2S^k_75 for k in {10, 30, 50, 100} (with the TaskNet at the same k).
- Head ablation at k = 100 (paper: 100), 75 %: relabel only, relabel + rescore, all three.
- Second baseline: the TaskNet's head fine-tuned on the same 75 % (features frozen, cached).
Every figure is reported with the R2SNet paper's thresholds (``map``: TaskNet conf >= 0.75, R2SNet
rho_c = 0.5, after class-agnostic NMS 0.5; TP / FP / BFD at the same thresholds) and over the
full curve (``map_full``); R2S settings also report the continuous expected-value confidence
(``expected``) as an alternative decoding of the same network.

BFNet is frozen during these adaptations (as in ``r2snet.adaptation``'s default), so its
feature maps are computed once per environment and shared by all settings.

Nothing here knows the named environments: an environment given only by a JSON file
(``--env-file``) runs the same way.

Imports: torch, matplotlib and the models load inside the functions, because ``ExperimentConfig``
builds `fleet experiments`' flags without them.
"""
from __future__ import annotations

import copy
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cloud_tasknet.inference import ProposalModel
from fleet.sim.dataset import load_or_render
from fleet.sim.environment import TARGET_ENVIRONMENTS, load_environment
from perception_common.config import check_types, require, setting
from perception_common.metrics import detection_metrics
from perception_common.runtime.child_processes import die_with_parent
from perception_common.runtime.malloc import tune_malloc
from perception_common.weights_path import resolve_weights
from r2snet.adaptation import split_indices
from r2snet.refine import RefineConfig, tasknet_baseline

__all__ = ["METRIC_KEYS", "DECODINGS", "ExperimentConfig", "quick_config", "protocol_split",
           "run_environment", "mean_over_envs", "markdown_tables", "plots", "summary", "run_experiments",
           "stderr_log"]

Log = Callable[[str], None]
METRIC_KEYS = ("map", "map_full", "tp", "fp", "bfd")
DECODINGS = ("expected", "soft")  # alternative decodings of the same R2SNet outputs (RefineConfig.confidence)


@dataclass
class ExperimentConfig:
    envs: tuple[str, ...] = setting((), "environment names or JSON files (empty: the 4 target environments)")
    env_files: tuple[str, ...] = setting((), "an extra environment given as a JSON file", flag="--env-file", repeatable=True)
    n_per_env: int = setting(400, "frames rendered per environment")
    test_share: float = setting(0.25, "share of each environment's frames held out for the test")
    seed: int = setting(0, "rendering, split and training seed")
    tasknet: str = setting("weights/tasknet_general.safetensors", "TaskNet weights")
    pretrained: str | None = setting(None, "pre-trained R2SNet weights (none: weights/r2snet_pretrained.safetensors)")
    fractions: tuple[float, ...] = setting((0.25, 0.5, 0.75), "Table I data shares (of all the env's frames)")
    ks: tuple[int, ...] = setting((10, 30, 50, 100), "proposal counts k of Fig. 4")
    table_k: int = setting(30, "proposals per image of Table I")
    ablation_k: int = setting(100, "proposals per image of the head ablation")
    ablation: bool = setting(True, "run the head ablation (relabel, relabel + rescore)")
    epochs: int = setting(60, "R2SNet adaptation epochs")
    lr: float = setting(1e-3, "R2SNet adaptation learning rate")
    head_finetune: bool = setting(True, "run the TaskNet head fine-tune baseline")
    head_ft_epochs: int = setting(30, "epochs of the head fine-tune baseline")
    head_ft_lr: float = setting(1e-3, "learning rate of the head fine-tune baseline")
    out: str = setting("runs/experiments", "folder of the tables, plots and JSON results")
    cache_dir: str | None = setting(None, "sim render cache (none: the sim's default)")
    workers: int = setting(2, "render processes")
    env_workers: int = setting(1, "environments run side by side in separate processes")
    threads: int = setting(1, "torch threads; see AdaptationConfig.threads for why 1")

    def __post_init__(self) -> None:
        check_types(self)
        self.envs, self.env_files = tuple(self.envs), tuple(self.env_files)
        self.fractions = tuple(float(f) for f in self.fractions)
        self.ks = tuple(int(k) for k in self.ks)
        require(self, "test_share", 0 < self.test_share < 1, "must lie in (0, 1)")
        require(self, "fractions", all(0 < f <= 1 - self.test_share + 1e-9 for f in self.fractions),
                f"must lie in (0, {1 - self.test_share}] (the rest is the test share)")
        require(self, "ks", bool(self.ks) and min(self.ks) >= 1, "must be proposal counts >= 1")
        for name in ("n_per_env", "table_k", "ablation_k", "epochs", "head_ft_epochs", "workers", "env_workers", "threads"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")


def quick_config(cfg: ExperimentConfig) -> ExperimentConfig:
    """A cheaper variant with the same structure: fewer frames, epochs and settings (Table I at
    25 / 75 %, Fig. 4 at k = 10 / 30, the ablation at k = 30, two environments at a time)."""
    return ExperimentConfig(**{**asdict(cfg), "n_per_env": min(cfg.n_per_env, 200), "fractions": (0.25, 0.75),
                               "ks": (10, 30), "ablation_k": 30, "epochs": min(cfg.epochs, 20),
                               "head_ft_epochs": min(cfg.head_ft_epochs, 10), "env_workers": max(cfg.env_workers, 2)})


# ------------------------------------------------------------------------- one environment
def _metrics_of(dets, samples, threshold: float) -> dict:
    m = detection_metrics([(d.boxes, d.scores, d.labels) for d in dets], samples, threshold, nms_iou=None)
    return {k: float(m[k]) for k in METRIC_KEYS}


def _baseline_metrics(proposals, samples, k: int) -> dict:
    dets = [tasknet_baseline(p, s.width, s.height, k, 0.5, 0.0) for p, s in zip(proposals, samples)]
    return _metrics_of(dets, samples, 0.75)


def protocol_split(n: int, test_share: float, seed: int) -> tuple[list[int], list[int]]:
    """The R2SNet paper's split of one environment's n frames -> (pool, test) indices: a seeded test
    share, and the pool shuffled once more so that the 25 / 50 / 75 % training sets are nested
    prefixes of it."""
    pool_idx, test_idx = split_indices(n, test_share, seed)
    order = np.random.default_rng(seed + 1).permutation(len(pool_idx))
    return [pool_idx[i] for i in order], test_idx


@dataclass
class _EnvData:
    """One environment's frames, split, proposals and frozen BFNet features, shared by its settings."""
    samples: list
    pool_idx: list[int]
    test: list
    props: list  # every frame's top-kmax proposals
    test_props: list
    feats: object  # BFNet's IF of every frame
    feats_flip: object  # mirrored IF of the pool frames (zeros elsewhere)
    test_feats: object  # IF of the test frames
    kmax: int


def _settings(cfg: ExperimentConfig) -> list[tuple[str, int, float, tuple[str, ...]]]:
    """The R2SNet settings of one environment: (name, k, training share, heads) for Table I,
    Fig. 4 and the head ablation."""
    all_heads = ("relabel", "rescore", "suppress")
    settings = [(f"r2s_k{cfg.table_k}_{int(round(f * 100))}", cfg.table_k, f, all_heads) for f in cfg.fractions]
    f_max = max(cfg.fractions)
    for k in cfg.ks:
        if k != cfg.table_k:
            settings.append((f"r2s_k{k}_{int(round(f_max * 100))}", k, f_max, all_heads))
    if cfg.ablation:
        settings.append((f"ablation_relabel_k{cfg.ablation_k}", cfg.ablation_k, f_max, ("relabel",)))
        settings.append((f"ablation_relabel_rescore_k{cfg.ablation_k}", cfg.ablation_k, f_max, ("relabel", "rescore")))
        if cfg.ablation_k not in cfg.ks:
            settings.append((f"r2s_k{cfg.ablation_k}_{int(round(f_max * 100))}", cfg.ablation_k, f_max, all_heads))
    return settings


def _env_data(env, cfg: ExperimentConfig, tasknet, pretrained, log: Log) -> _EnvData:
    """Render (or load) the environment's frames, split them, and compute what every setting
    reuses: the TaskNet's proposals and BFNet's features (BFNet is frozen: IF of every image
    once, mirrored IF of the pool images once)."""
    import torch

    from r2snet.training import build_data, compute_features

    samples = load_or_render(env, cfg.n_per_env, cfg.seed, cfg.cache_dir, cfg.workers)
    pool_idx, test_idx = protocol_split(len(samples), cfg.test_share, cfg.seed)
    test = [samples[i] for i in test_idx]
    kmax = max([*cfg.ks, cfg.table_k, cfg.ablation_k])
    props = tasknet.propose_topk([s.image for s in samples], kmax)
    log(f"  {env.name}: {len(samples)} frames, {len(pool_idx)} pool / {len(test)} test")
    all_data = build_data(samples, props, 1, pretrained.config)
    feats = compute_features(pretrained.bfnet, all_data.images)
    feats_flip = torch.zeros_like(feats)
    feats_flip[pool_idx] = compute_features(pretrained.bfnet, all_data.images[pool_idx], flip=True)
    del all_data
    return _EnvData(samples, pool_idx, test, props, [props[i] for i in test_idx], feats, feats_flip, feats[test_idx], kmax)


def _run_setting(d: _EnvData, cfg: ExperimentConfig, pretrained, k: int, frac: float, heads: tuple[str, ...]) -> dict:
    """R2SNet adapted from ``pretrained`` on the first ``frac`` of the pool at ``k`` with
    ``heads`` -> its metrics on the test frames (each decoding), loss and seconds."""
    from r2snet.training import R2STrainConfig, build_data, detections_from_outputs, predict_outputs, train_r2snet

    t = time.monotonic()
    mcfg = pretrained.config
    n_train = max(2, int(round(frac * len(d.samples))))
    tr_idx = d.pool_idx[:min(n_train, len(d.pool_idx))]
    train = build_data([d.samples[i] for i in tr_idx], [d.props[i] for i in tr_idx], k, mcfg)
    test_data = build_data(d.test, d.test_props, k, mcfg)
    model = copy.deepcopy(pretrained)
    bs = 8 if len(train) < 120 else 16
    tcfg = R2STrainConfig(epochs=cfg.epochs, batch_size=bs, lr=cfg.lr, heads=heads, seed=cfg.seed)
    hist = train_r2snet(model, train, tcfg, features=(d.feats[tr_idx], d.feats_flip[tr_idx]))
    outputs = predict_outputs(model, test_data, d.test_feats)
    entry = {"k": k, "fraction": frac, "n_train": len(train), "heads": list(heads)}
    entry.update(_metrics_of(detections_from_outputs(test_data, outputs, RefineConfig(k=k, conf_threshold=0.0, heads=heads)), d.test, 0.5))
    for variant in DECODINGS:
        if variant == "expected" and "rescore" not in heads:
            continue
        entry[variant] = _metrics_of(detections_from_outputs(test_data, outputs, RefineConfig(k=k, conf_threshold=0.0, heads=heads,
                                                                                              confidence=variant)), d.test, 0.5)
    entry["train_loss"] = [round(hist[0], 4), round(hist[-1], 4)]
    entry["seconds"] = round(time.monotonic() - t, 1)
    return entry


def _run_head_finetune(d: _EnvData, cfg: ExperimentConfig, tasknet) -> dict:
    """The baseline of fine-tuning the TaskNet's head on the largest training share."""
    from cloud_tasknet.head_finetune import finetune_tasknet_head

    t = time.monotonic()
    f_max = max(cfg.fractions)
    tr_idx = d.pool_idx[:min(int(round(f_max * len(d.samples))), len(d.pool_idx))]
    ft = finetune_tasknet_head(tasknet.model, [d.samples[i] for i in tr_idx], cfg.head_ft_epochs, cfg.head_ft_lr, seed=cfg.seed)
    ft_props = ProposalModel(ft, top_k=d.kmax).propose_topk([s.image for s in d.test], d.kmax)
    entry = {"k": cfg.table_k, "fraction": f_max, "n_train": len(tr_idx)}
    entry.update(_baseline_metrics(ft_props, d.test, cfg.table_k))
    entry["seconds"] = round(time.monotonic() - t, 1)
    return entry


def run_environment(env_name: str, cfg: ExperimentConfig, tasknet, pretrained, log: Log = print) -> dict:
    """All settings on one environment -> {setting: metrics} (+ "info")."""
    t_env = time.monotonic()
    env = load_environment(env_name)
    d = _env_data(env, cfg, tasknet, pretrained, log)
    results: dict[str, dict] = {}
    for k in sorted({cfg.table_k, *cfg.ks}):
        results[f"tasknet_k{k}"] = _baseline_metrics(d.test_props, d.test, k)
    for name, k, frac, heads in _settings(cfg):
        entry = results[name] = _run_setting(d, cfg, pretrained, k, frac, heads)
        log(f"    {name:<34} mAP {entry['map']:5.1f} (full {entry['map_full']:5.1f})  TP {entry['tp']:5.1f}  FP {entry['fp']:4.1f}"
            f"  BFD {entry['bfd']:5.1f}   [{entry['seconds']:.0f} s]")
    if cfg.head_finetune:
        entry = results[f"head_ft_k{cfg.table_k}_{int(round(max(cfg.fractions) * 100))}"] = _run_head_finetune(d, cfg, tasknet)
        log(f"    {'head fine-tune':<34} mAP {entry['map']:5.1f} (full {entry['map_full']:5.1f})  TP {entry['tp']:5.1f}"
            f"  FP {entry['fp']:4.1f}  BFD {entry['bfd']:5.1f}   [{entry['seconds']:.0f} s]")
    for k in sorted({cfg.table_k, *cfg.ks}):
        r = results[f"tasknet_k{k}"]
        log(f"    {'tasknet_k' + str(k):<34} mAP {r['map']:5.1f} (full {r['map_full']:5.1f})  TP {r['tp']:5.1f}  FP {r['fp']:4.1f}  BFD {r['bfd']:5.1f}")
    results["info"] = {"n_frames": len(d.samples), "n_test": len(d.test), "n_pool": len(d.pool_idx),
                       "seconds": round(time.monotonic() - t_env, 1),
                       "environment_file": str(getattr(env, "source", "") or env_name)}
    return results


# ---------------------------------------------------------------------------- reporting
def mean_over_envs(per_env: dict[str, dict]) -> dict:
    names = sorted({n for r in per_env.values() for n in r if n != "info"})
    out = {}
    for n in names:
        rows = [r[n] for r in per_env.values() if n in r]
        out[n] = {k: float(np.nanmean([row[k] for row in rows])) for k in METRIC_KEYS}
        for variant in DECODINGS:
            if all(variant in row for row in rows):
                out[n][variant] = {k: float(np.nanmean([row[variant][k] for row in rows])) for k in METRIC_KEYS}
    return out


def _fmt(v: float) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.1f}"


def markdown_tables(doc: dict) -> str:
    envs = list(doc["environments"])
    cols = envs + ["mean"]
    per = {**doc["environments"], "mean": doc["mean"]}
    cfg = doc["config"]
    lines = ["# R2SNet experiments on simulated environments", "",
             f"{cfg['n_per_env']} frames per environment, {int(cfg['test_share'] * 100)} % test share, {cfg['epochs']} epochs, "
             f"seed {cfg['seed']}. `map`: paper thresholds (TaskNet conf >= 0.75, R2SNet rho_c = 0.5, after NMS 0.5); "
             f"`full`: whole precision-recall curve. TP / FP / BFD in % of GT doors, at the R2SNet paper thresholds.", ""]

    def table(title: str, rows: list[tuple[str, str]]) -> None:
        lines.append(f"## {title}")
        lines.append("")
        head = "| setting | " + " | ".join(f"{c} mAP / full / TP / FP / BFD" for c in cols) + " |"
        lines.append(head)
        lines.append("|---|" + "---|" * len(cols))
        for label, key in rows:
            cells = []
            for c in cols:
                r = per[c].get(key)
                cells.append("n/a" if r is None else " / ".join(_fmt(r[m]) for m in METRIC_KEYS))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")

    tk = cfg["table_k"]
    rows = [(f"TaskNet (k={tk})", f"tasknet_k{tk}")]
    rows += [(f"R2S^{tk}_{int(round(f * 100))}", f"r2s_k{tk}_{int(round(f * 100))}") for f in cfg["fractions"]]
    fmax = int(round(max(cfg["fractions"]) * 100))
    ft = f"head_ft_k{tk}_{fmax}"
    if ft in doc["mean"]:
        rows.append((f"TaskNet head fine-tuned ({fmax} %)", ft))
    table("Table I: amount of data", rows)
    rows = []
    for k in sorted(set(cfg["ks"]) | {tk}):
        rows += [(f"TaskNet k={k}", f"tasknet_k{k}"), (f"R2S^{k}_{fmax}", f"r2s_k{k}_{fmax}")]
    table("Fig. 4: number of proposals", rows)
    if cfg["ablation"]:
        ak = cfg["ablation_k"]
        table(f"Head ablation (k={ak}, {fmax} %)", [("relabel", f"ablation_relabel_k{ak}"), ("relabel + rescore", f"ablation_relabel_rescore_k{ak}"),
                                                    ("relabel + rescore + suppress", f"r2s_k{ak}_{fmax}")])
    # other decodings of the same networks
    dec_rows = [k for k in doc["mean"] if any(v in doc["mean"][k] for v in DECODINGS)]
    if dec_rows:
        lines.append("## Decodings of the same networks (argmax bin = paper; expected = continuous confidence; "
                     "soft = nothing dropped, score P(door) x P(object) x E[IoU])")
        lines.append("")
        lines.append("| setting | mean mAP argmax / expected / soft | mean full argmax / expected / soft | BFD argmax / expected / soft |")
        lines.append("|---|---|---|---|")
        for k in dec_rows:
            m = doc["mean"][k]
            cells = []
            for metric in ("map", "map_full", "bfd"):
                cells.append(" / ".join([_fmt(m[metric])] + [_fmt(m[v][metric]) if v in m else "-" for v in DECODINGS]))
            lines.append(f"| {k} | " + " | ".join(cells) + " |")
        lines.append("")
    s = doc.get("summary", {})
    if s:
        lines.append("## Summary")
        lines.append("")
        for k, v in s.items():
            lines.append(f"- {k}: {v}")
        lines.append("")
    return "\n".join(lines)


def plots(doc: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = doc["config"]
    fmax = int(round(max(cfg["fractions"]) * 100))
    ks = sorted(set(cfg["ks"]) | {cfg["table_k"]})
    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, r in {**doc["environments"], "mean": doc["mean"]}.items():
        style = dict(lw=2.5, color="k") if name == "mean" else dict(lw=1)
        for ax, key in zip(axes, ("map", "map_full")):
            ax.plot(ks, [r.get(f"r2s_k{k}_{fmax}", {}).get(key, np.nan) for k in ks], marker="o", label=f"R2S {name}", **style)
            ax.plot(ks, [r.get(f"tasknet_k{k}", {}).get(key, np.nan) for k in ks], ls="--", marker="x", label=f"TaskNet {name}", **style)
    for ax, title in zip(axes, ("mAP (paper thresholds)", "mAP (full curve)")):
        ax.set_xlabel("k (proposals)")
        ax.set_title(title)
        ax.set_xticks(ks)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6, ncol=2)
    fig.suptitle(f"Fig. 4: R2S^k_{fmax} vs TaskNet")
    fig.tight_layout()
    p = out / "fig4_k.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)

    tk = cfg["table_k"]
    envs = list(doc["environments"]) + ["mean"]
    per = {**doc["environments"], "mean": doc["mean"]}
    keys = [f"tasknet_k{tk}"] + [f"r2s_k{tk}_{int(round(f * 100))}" for f in cfg["fractions"]]
    if f"head_ft_k{tk}_{fmax}" in doc["mean"]:
        keys.append(f"head_ft_k{tk}_{fmax}")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    width = 0.8 / len(keys)
    for ax, metric in zip(axes, ("map", "bfd")):
        for j, key in enumerate(keys):
            ax.bar(np.arange(len(envs)) + j * width, [per[e].get(key, {}).get(metric, np.nan) for e in envs], width, label=key)
        ax.set_xticks(np.arange(len(envs)) + width * (len(keys) - 1) / 2)
        ax.set_xticklabels(envs, rotation=20, fontsize=7)
        ax.set_title({"map": "mAP (paper thresholds)", "bfd": "BFD % (lower is better)"}[metric])
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    fig.suptitle("Table I: TaskNet vs R2S with 25 / 50 / 75 % of the data")
    fig.tight_layout()
    p = out / "table1.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    return paths


def summary(doc: dict) -> dict:
    cfg = doc["config"]
    tk = cfg["table_k"]
    fmax = int(round(max(cfg["fractions"]) * 100))
    main, base = f"r2s_k{tk}_{fmax}", f"tasknet_k{tk}"
    m = doc["mean"]
    if main not in m or base not in m:
        return {}
    per = doc["environments"]
    better = [e for e, r in per.items() if r[main]["map"] > r[base]["map"]]
    ratio = f"x{m[main]['map'] / m[base]['map']:.2f}" if m[base]["map"] > 0 else "ratio n/a: TaskNet mAP 0"
    return {
        f"mean mAP {base} -> {main}": f"{m[base]['map']:.1f} -> {m[main]['map']:.1f} ({ratio}; target >= 1.3)",
        "mean full-curve mAP": f"{m[base]['map_full']:.1f} -> {m[main]['map_full']:.1f}"
                               + (f" (soft decoding {m[main]['soft']['map_full']:.1f})" if "soft" in m[main] else ""),
        "mean BFD": f"{m[base]['bfd']:.1f} -> {m[main]['bfd']:.1f} ({'lower' if m[main]['bfd'] < m[base]['bfd'] else 'NOT lower'})",
        "environments where R2S beats the TaskNet (mAP)": f"{len(better)}/{len(per)} {better}",
    }


def run_experiments(cfg: ExperimentConfig, log: Log = print) -> dict:
    """The whole protocol; the caller (`fleet experiments run`) sets the process's torch
    threads (``cfg.threads``) and allocator first. Environment workers set their own."""
    t0 = time.monotonic()
    envs = list(cfg.envs or (() if cfg.env_files else TARGET_ENVIRONMENTS)) + list(cfg.env_files)
    if not resolve_weights(cfg.tasknet).is_file():
        raise FileNotFoundError(f"TaskNet weights not found: {cfg.tasknet}")
    from r2snet.model import load_pretrained

    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=max([*cfg.ks, cfg.table_k, cfg.ablation_k]))
    pretrained = load_pretrained(cfg.pretrained)
    log(f"experiments on {len(envs)} environments: {envs}")
    for name in envs:  # fail early on a bad environment name or file
        load_environment(name)
    per_env = {}
    if cfg.env_workers > 1 and len(envs) > 1:
        # the workers go with this process if it is killed (perception_common/runtime/child_processes.py)
        with ProcessPoolExecutor(min(cfg.env_workers, len(envs)), mp_context=mp.get_context("spawn"),
                                 initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            done = list(pool.map(_env_worker, [(name, asdict(cfg)) for name in envs]))
        for name, res in zip(envs, done):
            per_env[Path(name).stem if name.endswith(".json") else name] = res
    else:
        for name in envs:
            res = run_environment(name, cfg, tasknet, pretrained, log)
            per_env[Path(name).stem if name.endswith(".json") else name] = res
    doc = {"config": asdict(cfg), "environments": per_env, "mean": mean_over_envs(per_env),
           "tasknet": {"path": cfg.tasknet, "model_version": tasknet.model_version},
           "pretrained": str(cfg.pretrained or "weights/r2snet_pretrained.safetensors"), "seconds": round(time.monotonic() - t0, 1)}
    doc["summary"] = summary(doc)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2, default=str))
    tmp.replace(out / "results.json")
    (out / "results.md").write_text(markdown_tables(doc))
    doc["files"] = [str(out / "results.json"), str(out / "results.md")] + [str(p) for p in plots(doc, out)]
    log(f"wrote {', '.join(doc['files'])} ({doc['seconds'] / 60:.1f} min)")
    for k, v in doc["summary"].items():
        log(f"  {k}: {v}")
    return doc


def _env_worker(args: tuple[str, dict]) -> dict:
    """One environment in a worker process (spawned: loads its own models)."""
    import torch

    from r2snet.model import load_pretrained

    name, cfg_dict = args
    cfg = ExperimentConfig(**cfg_dict)
    tune_malloc()
    torch.set_num_threads(cfg.threads)
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=max([*cfg.ks, cfg.table_k, cfg.ablation_k]))
    return run_environment(name, cfg, tasknet, load_pretrained(cfg.pretrained), stderr_log)


def stderr_log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
