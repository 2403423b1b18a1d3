"""Does choosing what to label pay? (`fleet experiments selection`; issue #20's target:
60 uncertainty-selected frames give at least the gain of 120 randomly chosen ones.)

Per target environment and seed: ``n_pool`` labelled frames (the robot's first upload), then
``n_candidates`` unlabelled frames of its operation, and ``n_test`` unseen frames every adapter
is scored on. The round-1 adapter (the anchored head, r2snet/anchored.py) is fitted on the pool;
its detections on the candidates are what the robot would have published, and the TaskNet's
proposals what it would have recorded (perception_common/recording.py). Then:

- ``selected``: ``n_selected`` candidates chosen by ``strategy`` (fleet/labelling/selection.py),
  labelled by the simulator's truth, added to the pool, a new adapter fitted;
- ``random``: ``n_random`` candidates drawn at random, the same way;
- ``pool``: the round-1 adapter itself, the reference of the gains.

Each is scored on the test frames on the yardstick's operating curve (TP@BFD) and full-curve
mAP, with bootstrap intervals (perception_common/yardstick.py); the comparisons are paired (the
same bootstrap rows of the same test frames). The means over the environments and seeds come
with the interval of the mean (each run resampled on its own, ``mean_interval``).
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from cloud_tasknet.inference import ProposalModel
from fleet.experiments.yardstick import curve_figures
from fleet.labelling.embeddings import embed_images
from fleet.labelling.selection import STRATEGIES, SelectionConfig, frame_uncertainty, select_indices
from fleet.sim.dataset import load_or_render
from fleet.sim.environment import TARGET_ENVIRONMENTS, load_environment
from perception_common.config import check_types, require, setting
from perception_common.yardstick import bootstrap_weights, mean_interval
from r2snet.evaluation import summary

__all__ = ["ARMS", "SelectionExperimentConfig", "quick_selection_config", "run_one", "summarise_selection",
           "run_selection_experiment", "markdown"]

Log = Callable[[str], None]
ARMS = ("pool", "selected", "random")
METRICS = ("tp_at_bfd", "map_full")


@dataclass
class SelectionExperimentConfig:
    envs: tuple[str, ...] = setting((), "environment names or JSON files (empty: the 4 target environments)")
    seeds: tuple[int, ...] = setting((0, 1, 2), "one run per seed and environment (rendering, split, training, bootstrap)")
    n_pool: int = setting(100, "labelled frames of the first upload")
    n_candidates: int = setting(400, "unlabelled frames of recorded operation the frames are chosen from")
    n_selected: int = setting(60, "frames the strategy chooses")
    n_random: int = setting(120, "frames drawn at random, the comparison")
    n_test: int = setting(300, "unseen frames every adapter is scored on")
    strategy: str = setting("uncertainty", "the selection strategy (fleet samples select --strategy)", choices=STRATEGIES)
    k: int = setting(30, "TaskNet proposals per image")
    n_boot: int = setting(1000, "bootstrap resamples of the test frames")
    tasknet: str = setting("weights/tasknet_general.safetensors", "TaskNet weights")
    pretrained: str | None = setting(None, "pre-trained R2SNet weights (none: weights/r2snet_pretrained.safetensors)")
    out: str = setting("runs/selection", "folder of selection.json")
    cache_dir: str | None = setting(None, "sim render cache (none: the sim's default)")
    workers: int = setting(2, "render processes")

    def __post_init__(self) -> None:
        check_types(self)
        self.envs, self.seeds = tuple(self.envs), tuple(self.seeds)
        require(self, "strategy", self.strategy in STRATEGIES, f"must be one of {', '.join(STRATEGIES)}")
        for name in ("n_pool", "n_selected", "n_random", "n_test", "k", "n_boot", "workers"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")
        require(self, "n_candidates", self.n_candidates >= max(self.n_selected, self.n_random),
                "must be at least n_selected and n_random")
        require(self, "seeds", len(self.seeds) >= 1, "needs at least one seed")


def quick_selection_config(cfg: SelectionExperimentConfig) -> SelectionExperimentConfig:
    """The same comparison at a scale that runs in a few minutes (one environment and seed)."""
    return replace(cfg, envs=cfg.envs or TARGET_ENVIRONMENTS[:1], seeds=cfg.seeds[:1], n_pool=30, n_candidates=80,
                   n_selected=10, n_random=20, n_test=60, n_boot=200)


@dataclass
class _Frames:
    """One run's frames, their proposals and the anchored head's inputs."""
    train: list  # the pool, then the candidates
    test: list
    train_props: list
    a_train: object
    a_test: object


def _prepare(env_name: str, seed: int, cfg: SelectionExperimentConfig, tasknet, pretrained) -> _Frames:
    from r2snet.anchored import build_anchored_data
    from r2snet.training import build_data, compute_features

    n_train = cfg.n_pool + cfg.n_candidates
    samples = load_or_render(load_environment(env_name), n_train + cfg.n_test, seed, cfg.cache_dir, cfg.workers)
    order = np.random.default_rng(seed).permutation(len(samples))
    train, test = [samples[i] for i in order[:n_train]], [samples[i] for i in order[n_train:]]
    props = tasknet.propose_topk([s.image for s in train + test], cfg.k)
    mcfg = pretrained.config
    train_data, test_data = build_data(train, props[:n_train], cfg.k, mcfg), build_data(test, props[n_train:], cfg.k, mcfg)
    f_train = compute_features(pretrained.bfnet, train_data.images)
    f_flip = compute_features(pretrained.bfnet, train_data.images, flip=True)
    a_train = build_anchored_data(pretrained, train_data, f_train, f_flip)
    a_test = build_anchored_data(pretrained, test_data, compute_features(pretrained.bfnet, test_data.images))
    return _Frames(train, test, props[:n_train], a_train, a_test)


def _published(preds: list, threshold: float) -> list[np.ndarray]:
    """What the robot publishes: the detections at or above its operating threshold, [M, 6]."""
    out = []
    for boxes, scores, labels in preds:
        on = scores >= threshold
        out.append(np.concatenate([boxes[on], scores[on, None], labels[on, None].astype(np.float32)], 1).astype(np.float32))
    return out


def _choose(fr: _Frames, cfg: SelectionExperimentConfig, seed: int, head, threshold: float) -> dict[str, list[int]]:
    """The candidates (indices into fr.train) each arm adds to the pool."""
    from r2snet.anchored import predict

    cand = list(range(cfg.n_pool, len(fr.train)))
    dets = _published(predict(head, fr.a_train.subset(cand), decoding="dual", operating_threshold=threshold), threshold)
    scfg = SelectionConfig(n=cfg.n_selected, strategy=cfg.strategy, adapter_threshold=min(max(threshold, 0.0), 1.0))
    scores = np.array([frame_uncertainty(fr.train_props[i], d, fr.train[i].width, fr.train[i].height, scfg).score
                       for i, d in zip(cand, dets)])
    emb = None
    if cfg.strategy in ("diverse", "uncertainty+diverse"):
        emb = embed_images(fr.train[i].image for i in cand)
    chosen, _ = select_indices(cfg.strategy, cfg.n_selected, scores, emb, seed)
    drawn, _ = select_indices("random", cfg.n_random, np.zeros(len(cand)), seed=seed)
    return {"pool": [], "selected": [cand[i] for i in chosen], "random": [cand[i] for i in drawn]}


def run_one(env_name: str, seed: int, cfg: SelectionExperimentConfig, tasknet, pretrained,
            log: Log = print) -> tuple[dict, dict]:
    """One environment and seed -> ({arm: figures} + "info", {arm/metric: bootstrap rows [B]})."""
    from r2snet.anchored import AnchoredTrainConfig, fit_anchored, predict

    t0 = time.monotonic()
    fr = _prepare(env_name, seed, cfg, tasknet, pretrained)
    weights = bootstrap_weights(sum(1 for s in fr.test if len(s.boxes)), cfg.n_boot, seed)
    pool = list(range(cfg.n_pool))
    head0, info0 = fit_anchored(fr.a_train.subset(pool), AnchoredTrainConfig(seed=seed))
    adds = _choose(fr, cfg, seed, head0, info0["threshold"])
    res: dict = {}
    boots: dict = {}
    ref = None
    for arm in ARMS:
        head, info = (head0, info0) if arm == "pool" else fit_anchored(fr.a_train.subset(pool + adds[arm]), AnchoredTrainConfig(seed=seed))
        preds = predict(head, fr.a_test, decoding="dual", operating_threshold=info["threshold"])
        m, scored = summary(preds, fr.test, info["threshold"], weights, ref)
        curve, tp_rows = curve_figures(scored, weights)
        res[arm] = {**{k: m[k] for k in ("map_full", "map_full_lo", "map_full_hi", "tp", "fp", "bfd")}, **curve,
                    "n_train": len(pool) + len(adds[arm]), "threshold": info["threshold"], "epochs": info["epochs"]}
        boots[f"{arm}/map_full"], boots[f"{arm}/tp_at_bfd"] = scored.map_full(weights), tp_rows
        ref = scored if ref is None else ref
        log(f"    {arm:<9} +{len(adds[arm]):>3} frames: TP@BFD {curve['tp_at_bfd']:5.1f} [{curve['tp_at_bfd_lo']:5.1f}, "
            f"{curve['tp_at_bfd_hi']:5.1f}]  full mAP {m['map_full']:5.1f} [{m['map_full_lo']:5.1f}, {m['map_full_hi']:5.1f}]")
    res["info"] = {"env": env_name, "seed": seed, "n_test_with_doors": int(weights.shape[1]),
                   "selected_with_doors": sum(1 for i in adds["selected"] if len(fr.train[i].boxes)),
                   "random_with_doors": sum(1 for i in adds["random"] if len(fr.train[i].boxes)),
                   "seconds": round(time.monotonic() - t0, 1)}
    return res, boots


def _paired(run_boots: list[dict], runs: list[dict], a: str, b: str, metric: str) -> dict:
    """mean over runs of metric(a) - metric(b), with the interval of the mean of the paired rows."""
    diff = float(np.mean([r[a][metric] - r[b][metric] for r in runs]))
    lo, hi = mean_interval([bt[f"{a}/{metric}"] - bt[f"{b}/{metric}"] for bt in run_boots])
    return {"diff": diff, "lo": lo, "hi": hi}


def summarise_selection(runs: list[dict], run_boots: list[dict]) -> dict:
    """Means over the runs with intervals; the gains over the pool and the target."""
    mean = {}
    for arm in ARMS:
        mean[arm] = {}
        for metric in METRICS:
            lo, hi = mean_interval([bt[f"{arm}/{metric}"] for bt in run_boots])
            mean[arm].update({metric: float(np.mean([r[arm][metric] for r in runs])), f"{metric}_lo": lo, f"{metric}_hi": hi})
    gains = {arm: {m: _paired(run_boots, runs, arm, "pool", m) for m in METRICS} for arm in ("selected", "random")}
    versus = {m: _paired(run_boots, runs, "selected", "random", m) for m in METRICS}
    per_run_met = [all(r["selected"][m] >= r["random"][m] for m in METRICS) for r in runs]
    target = {"selected gain >= random gain on TP@BFD and full-curve mAP (mean over runs)": {
        "tp_at_bfd": versus["tp_at_bfd"], "map_full": versus["map_full"],
        "met": bool(versus["tp_at_bfd"]["diff"] >= 0 and versus["map_full"]["diff"] >= 0),
        "beyond_noise": bool(versus["tp_at_bfd"]["lo"] > 0 and versus["map_full"]["lo"] > 0),
        "runs_met": f"{sum(per_run_met)}/{len(runs)}"}}
    return {"mean": mean, "gains_over_pool": gains, "selected_vs_random": versus, "targets": target}


def run_selection_experiment(cfg: SelectionExperimentConfig, log: Log = print) -> dict:
    """Every environment and seed -> the JSON document (also ``cfg.out``/selection.json)."""
    from r2snet.model import load_pretrained

    t0 = time.monotonic()
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    pretrained = load_pretrained(cfg.pretrained)
    runs, run_boots = [], []
    for env in cfg.envs or TARGET_ENVIRONMENTS:
        for seed in cfg.seeds:
            log(f"  {env} seed {seed}:")
            res, boots = run_one(env, seed, cfg, tasknet, pretrained, log)
            runs.append(res)
            run_boots.append(boots)
    doc = {"config": asdict(cfg), "runs": runs, **summarise_selection(runs, run_boots),
           "seconds": round(time.monotonic() - t0, 1)}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "selection.json").write_text(json.dumps(doc, indent=1, default=_json_default))
    for name, t in doc["targets"].items():
        log(f"  target: {name}: {t}")
    return doc


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


def markdown(doc: dict) -> str:
    """The per-arm means with intervals and the paired comparison, as a table."""
    fmt = lambda d, k: f"{d[k]:.1f} [{d[k + '_lo']:.1f}, {d[k + '_hi']:.1f}]"  # noqa: E731
    pair = lambda d: f"{d['diff']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}]"  # noqa: E731
    c = doc["config"]
    lines = [f"| arm (frames added to the {c['n_pool']}-frame pool) | TP@BFD | full-curve mAP | gain TP@BFD | gain mAP |",
             "|---|---|---|---|---|"]
    for arm, added in (("pool", 0), ("selected", c["n_selected"]), ("random", c["n_random"])):
        g = doc["gains_over_pool"].get(arm)
        lines.append(f"| {arm} (+{added}) | {fmt(doc['mean'][arm], 'tp_at_bfd')} | {fmt(doc['mean'][arm], 'map_full')} | "
                     f"{pair(g['tp_at_bfd']) if g else '-'} | {pair(g['map_full']) if g else '-'} |")
    v = doc["selected_vs_random"]
    lines += ["", f"{c['strategy']} {c['n_selected']} vs random {c['n_random']}: TP@BFD {pair(v['tp_at_bfd'])}, "
              f"full-curve mAP {pair(v['map_full'])} (paired, mean over {len(doc['runs'])} runs)"]
    return "\n".join(lines)
