"""Does choosing what to label pay? (`fleet experiments selection`; issue #20's target:
60 uncertainty-selected frames give at least the gain of 120 randomly chosen ones.)

Per target environment and seed: ``n_pool`` labelled frames (the robot's first upload), then
``n_candidates`` unlabelled frames of its operation, and ``n_test`` unseen frames every adapter
is scored on. The round-1 adapter (``method``: the shipped ``anchored_image``, the anchored head
with its image branch, or the plain ``anchored`` head; fitted by the worker's own functions,
r2snet/anchored.py and r2snet/image_branch_training.py) is fitted on the pool; its detections on
the candidates are what the robot would have published, and the TaskNet's proposals what it
would have recorded (perception_common/recording.py). Then:

- ``selected``: ``n_selected`` candidates chosen by ``strategy`` (fleet/labelling/selection.py),
  labelled by the simulator's truth, added to the pool, a new adapter fitted;
- ``random``: ``n_random`` candidates drawn at random, the same way;
- ``pool``: the round-1 adapter itself, the reference of the gains.

Each is scored on the test frames on the yardstick's operating curve (TP@BFD) and full-curve
mAP, with bootstrap intervals (perception_common/yardstick.py); the comparisons are paired (the
same bootstrap rows of the same test frames). The means over the environments and seeds come
with the interval of the mean (each run resampled on its own, ``mean_interval``).

Each finished (environment, seed) run is written to ``out``/runs/ at once; a later call with the
same settings reads it back instead of running it again, so a stopped run resumes.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cloud_tasknet.inference import ProposalModel
from fleet.experiments.environment_runs import EnvironmentRunConfig
from fleet.experiments.yardstick import curve_figures
from fleet.labelling.embeddings import embed_images
from fleet.labelling.selection import STRATEGIES, SelectionConfig, frame_uncertainty, select_indices
from fleet.sim.dataset import load_or_render
from fleet.sim.environment import TARGET_ENVIRONMENTS, load_environment
from perception_common.config import require, setting
from perception_common.yardstick import bootstrap_weights, mean_interval
from r2snet.evaluation import summary

__all__ = ["ARMS", "ADAPTERS", "SelectionExperimentConfig", "quick_selection_config", "run_one", "summarise_selection",
           "run_selection_experiment", "store_run", "load_stored_run", "markdown"]

Log = Callable[[str], None]
ARMS = ("pool", "selected", "random")
METRICS = ("tp_at_bfd", "map_full")
ADAPTERS = ("anchored", "anchored_image")  # r2snet/adaptation.py's methods this experiment fits
# settings that do not change a run's figures: a stored run with the others equal is reused
_NOT_IN_RUN = ("envs", "seeds", "out", "cache_dir", "workers")


@dataclass
class SelectionExperimentConfig(EnvironmentRunConfig):
    seeds: tuple[int, ...] = setting((0, 1, 2), "one run per seed and environment (rendering, split, training, bootstrap)")
    n_pool: int = setting(100, "labelled frames of the first upload")
    n_candidates: int = setting(400, "unlabelled frames of recorded operation the frames are chosen from")
    n_selected: int = setting(60, "frames the strategy chooses")
    n_random: int = setting(120, "frames drawn at random, the comparison")
    n_test: int = setting(300, "unseen frames every adapter is scored on")
    strategy: str = setting("uncertainty", "the selection strategy (fleet samples select --strategy)", choices=STRATEGIES)
    method: str = setting("anchored_image", "the adapter each arm fits (the worker's default: anchored_image)", choices=ADAPTERS)
    out: str = setting("runs/selection", "folder of selection.json")

    def __post_init__(self) -> None:
        super().__post_init__()
        self.seeds = tuple(self.seeds)
        for name in ("n_pool", "n_selected", "n_random", "n_test"):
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
    """One run's frames, their proposals, the anchored head's inputs and the images at BFNet's size."""
    train: list  # the pool, then the candidates
    test: list
    train_props: list
    a_train: object
    a_test: object
    train_images: Any  # uint8 [N, h, w, 3] (R2SData.images): the image branch's crops
    test_images: Any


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
    return _Frames(train, test, props[:n_train], a_train, a_test, train_data.images, test_data.images)


@dataclass
class _Adapter:
    """A fitted adapter of ``method``: the anchored head, and its image branch (None for ``anchored``)."""
    head: object
    branch: object
    info: dict  # "threshold", "epochs" (the head's); the branch's "decoding" and "branch_epochs"


def _fit(fr: _Frames, idx: list[int], cfg: SelectionExperimentConfig, seed: int, bcfg) -> _Adapter:
    """The worker's fit (r2snet/adaptation.py) of ``cfg.method`` on the frames ``idx`` of fr.train."""
    from r2snet.anchored import AnchoredTrainConfig, fit_anchored
    from r2snet.image_branch_training import fit_image_adapter

    data = fr.a_train.subset(idx)
    head, info = fit_anchored(data, AnchoredTrainConfig(seed=seed))
    if cfg.method == "anchored":
        return _Adapter(head, None, {"threshold": info["threshold"], "epochs": info["epochs"], "decoding": "dual"})
    branch, binfo = fit_image_adapter(data, fr.train_images[idx], head, bcfg)
    return _Adapter(head, branch, {"threshold": binfo["threshold"], "epochs": info["epochs"], "decoding": binfo["decoding"],
                                   "branch_epochs": binfo["epochs"]})


def _predict(adapter: _Adapter, data, images, bcfg) -> list:
    """The adapter's detections (boxes, scores, labels) at its operating point's decoding."""
    from r2snet.anchored import predict
    from r2snet.image_branch_training import predict_image_adapter

    if adapter.branch is None:
        return predict(adapter.head, data, decoding="dual", operating_threshold=adapter.info["threshold"])
    return predict_image_adapter(adapter.head, adapter.branch, adapter.info, data, images, bcfg)


def _published(preds: list, threshold: float) -> list[np.ndarray]:
    """What the robot publishes: the detections at or above its operating threshold, [M, 6]."""
    out = []
    for boxes, scores, labels in preds:
        on = scores >= threshold
        out.append(np.concatenate([boxes[on], scores[on, None], labels[on, None].astype(np.float32)], 1).astype(np.float32))
    return out


def _choose(fr: _Frames, cfg: SelectionExperimentConfig, seed: int, round1: _Adapter, bcfg) -> dict[str, list[int]]:
    """The candidates (indices into fr.train) each arm adds to the pool, scored by what the
    round-1 adapter would have published on them."""
    cand = list(range(cfg.n_pool, len(fr.train)))
    threshold = round1.info["threshold"]
    dets = _published(_predict(round1, fr.a_train.subset(cand), fr.train_images[cand], bcfg), threshold)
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
    from r2snet.image_branch_training import branch_config

    t0 = time.monotonic()
    fr = _prepare(env_name, seed, cfg, tasknet, pretrained)
    bcfg = branch_config(cfg.image_branch_prior if cfg.method == "anchored_image" else None, seed=seed)
    weights = bootstrap_weights(sum(1 for s in fr.test if len(s.boxes)), cfg.n_boot, seed)
    pool = list(range(cfg.n_pool))
    round1 = _fit(fr, pool, cfg, seed, bcfg)
    adds = _choose(fr, cfg, seed, round1, bcfg)
    res: dict = {}
    boots: dict = {}
    ref = None
    for arm in ARMS:
        adapter = round1 if arm == "pool" else _fit(fr, pool + adds[arm], cfg, seed, bcfg)
        preds = _predict(adapter, fr.a_test, fr.test_images, bcfg)
        m, scored = summary(preds, fr.test, adapter.info["threshold"], weights, ref)
        curve, tp_rows = curve_figures(scored, weights)
        res[arm] = {**{k: m[k] for k in ("map_full", "map_full_lo", "map_full_hi", "tp", "fp", "bfd")}, **curve,
                    "n_train": len(pool) + len(adds[arm]), **adapter.info}
        boots[f"{arm}/map_full"], boots[f"{arm}/tp_at_bfd"] = scored.map_full(weights), tp_rows
        ref = scored if ref is None else ref
        log(f"    {arm:<9} +{len(adds[arm]):>3} frames: TP@BFD {curve['tp_at_bfd']:5.1f} [{curve['tp_at_bfd_lo']:5.1f}, "
            f"{curve['tp_at_bfd_hi']:5.1f}]  full mAP {m['map_full']:5.1f} [{m['map_full_lo']:5.1f}, {m['map_full_hi']:5.1f}]")
    res["info"] = {"env": env_name, "seed": seed, "method": cfg.method, "n_test_with_doors": int(weights.shape[1]),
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


def run_selection_experiment(cfg: SelectionExperimentConfig, log: Log = print, stored_only: bool = False) -> dict:
    """Every environment and seed -> the JSON document (also ``cfg.out``/selection.json).
    ``stored_only``: run nothing, summarise the runs already stored with these settings (a
    partial run lists the others under "missing")."""
    t0 = time.monotonic()
    out = Path(cfg.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    models: tuple = ()
    runs, run_boots, missing, reused = [], [], [], 0
    for env in cfg.environments():
        for seed in cfg.seeds:
            log(f"  {env} seed {seed}:")
            stored = load_stored_run(out, env, seed, cfg)
            if stored is not None:
                log(f"    read back from {_run_path(out, env, seed).name} ({stored[0]['info']['seconds']} s when it ran)")
                reused += 1
            elif stored_only:
                missing.append(f"{env} seed {seed}")
                continue
            else:
                models = models or _load_models(cfg)
                stored = run_one(env, seed, cfg, *models, log)
                store_run(out, env, seed, cfg, *stored)
            runs.append(stored[0])
            run_boots.append(stored[1])
    if not runs:
        raise ValueError(f"no run stored in {out.name}/runs with these settings")
    doc = {"config": asdict(cfg), "runs": runs, **summarise_selection(runs, run_boots),
           "seconds": round(time.monotonic() - t0, 1), "runs_read_back": reused,
           "run_seconds": round(sum(r["info"]["seconds"] for r in runs), 1), **({"missing": missing} if missing else {})}
    (out / "selection.json").write_text(json.dumps(doc, indent=1, default=_json_default))
    for name, t in doc["targets"].items():
        log(f"  target: {name}: {t}")
    return doc


def _load_models(cfg: SelectionExperimentConfig) -> tuple:
    """(TaskNet, pre-trained R2SNet), loaded once the first run has to be made."""
    from r2snet.model import load_pretrained

    return ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k), load_pretrained(cfg.pretrained)


def _run_key(cfg: SelectionExperimentConfig) -> dict:
    """The settings a run's figures depend on (a stored run is reused only when they match)."""
    return {k: v for k, v in json.loads(json.dumps(asdict(cfg), default=_json_default)).items() if k not in _NOT_IN_RUN}


def _run_path(out: Path, env: str, seed: int) -> Path:
    return out / "runs" / f"{Path(env).stem if env.endswith('.json') else env}_seed{seed}.json"


def store_run(out: Path, env: str, seed: int, cfg: SelectionExperimentConfig, res: dict, boots: dict) -> None:
    """One finished run: its figures and settings (json) and its bootstrap rows (npz, beside it)."""
    path = _run_path(out, env, seed)
    np.savez_compressed(path.with_suffix(".npz"), **boots)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"settings": _run_key(cfg), "run": res}, indent=1, default=_json_default))
    tmp.replace(path)  # the json last: a run counts as stored only once both files are whole


def load_stored_run(out: Path, env: str, seed: int, cfg: SelectionExperimentConfig) -> tuple[dict, dict] | None:
    """The stored run of ``env`` and ``seed`` made with the same settings, or None."""
    path = _run_path(out, env, seed)
    if not path.is_file() or not path.with_suffix(".npz").is_file():
        return None
    doc = json.loads(path.read_text())
    if doc.get("settings") != _run_key(cfg):
        return None
    with np.load(path.with_suffix(".npz")) as z:
        return doc["run"], {k: z[k] for k in z.files}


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
    if doc.get("missing"):
        lines += ["", f"partial: {len(doc['runs'])} runs; not run: {', '.join(doc['missing'])}"]
    lines += ["", f"{c['strategy']} {c['n_selected']} vs random {c['n_random']}: TP@BFD {pair(v['tp_at_bfd'])}, "
              f"full-curve mAP {pair(v['map_full'])} (paired, mean over {len(doc['runs'])} runs; adapter "
              f"{c.get('method', 'anchored')})"]
    return "\n".join(lines)
