"""The honest yardstick on simulated target environments (`fleet experiments yardstick`).

Per environment: ``n_pool`` labelled pool frames (what a robot uploads, ~300) and ``n_test``
unseen test frames (>= 300), rendered with one seed; every method is fitted on the pool only
and scored on the test frames:

- ``tasknet_075``: the paper's baseline, the TaskNet at confidence 0.75;
- ``recalibrated``: the TaskNet with a per-robot class bias and F1 threshold fitted on the pool
  (``r2snet.recalibrated``); its full curve is the TaskNet's unless the bias relabels boxes;
- ``tasknet_dual``: the TaskNet's own proposals with the anchored adapter's dual decoding and
  nothing learnt (an untrained head), threshold chosen on the pool: how much of the adapter's
  gain the decoding alone gives;
- ``anchored``: the shipped adapter, residual logits on the TaskNet (``r2snet.anchored``),
  with all of the pool and with a third of it (``anchored_small``: the paper's 25 % of the
  data against its 75 %);
- ``r2snet``: the paper's R2SNet adaptation (argmax decoding, rho_c 0.5) on all of the pool;
- ``head_ft``: the TaskNet's detection head fine-tuned on the pool (recalibrated after);
- ``full_ft``: the whole TaskNet fine-tuned on the pool for ``full_ft_seconds`` of CPU time,
  about an adapter's budget;
- ``ceiling_ft`` (opt-in, minutes per environment): the whole TaskNet fine-tuned on the pool
  plus ``ceiling_frames`` more frames of the environment for ``ceiling_seconds``: a TaskNet
  that has seen plenty of the environment (a shortened form of training on general + target
  frames with the same recipe);
- ceilings: ``topk_recall`` (% of GT doors that some top-k proposal covers at IoU >= 0.5: no
  rescoring of the proposals can recall more) and ``oracle`` (the proposals rescored by their
  true IoU and labelled with the true class: the best a rescoring could reach over the curve).

Every method reports ``map_full`` (primary) with a bootstrap 95 % interval over the test
frames and its paired difference to ``recalibrated``; an operating point chosen on the pool
(the F1 threshold; 0.75 for ``tasknet_075``, rho_c 0.5 for ``r2snet``) with TP / FP / BFD there
and ``map`` truncated at it (the paper's thresholded mAP); and ``bfd_recal_at_tp``: the lowest
BFD the recalibrated TaskNet reaches on the test frames with at least the method's TP rate.
"""
from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cloud_tasknet.inference import ProposalModel
from fleet.sim.dataset import load_or_render
from fleet.sim.environment import TARGET_ENVIRONMENTS, load_environment
from perception_common.boxes import cxcywh_norm_to_xyxy, nms, pairwise_iou
from perception_common.yardstick import Scored, bootstrap_weights, mean_interval
from r2snet.adaptation import load_pretrained
from r2snet.evaluation import summary
from r2snet.recalibrated import fit_recalibration, recalibrated_detections
from r2snet.refine import RefineConfig, tasknet_baseline

Log = Callable[[str], None]
METHODS = ("tasknet_075", "recalibrated", "tasknet_dual", "anchored", "anchored_small", "r2snet", "head_ft", "full_ft",
           "ceiling_ft", "oracle")
DEFAULT_METHODS = tuple(m for m in METHODS if m != "ceiling_ft")  # the ceiling trains for minutes per environment


@dataclass
class YardstickConfig:
    envs: tuple[str, ...] = ()  # names or JSON files; empty: the four target environments
    n_pool: int = 300
    n_test: int = 300
    small_fraction: float = 1 / 3  # anchored_small: this share of the pool (25 % vs 75 % of the data)
    k: int = 30
    seed: int = 0
    n_boot: int = 1000
    tasknet: str = "weights/tasknet_general.safetensors"
    pretrained: str | None = None
    methods: tuple[str, ...] = DEFAULT_METHODS
    ceiling_frames: int = 2000
    ceiling_seconds: float = 300.0
    r2snet_epochs: int = 60
    head_ft_epochs: int = 30
    full_ft_seconds: float = 90.0
    out: str = "runs/yardstick"
    cache_dir: str | None = None
    workers: int = 2

    def __post_init__(self) -> None:
        self.envs, self.methods = tuple(self.envs), tuple(self.methods)
        bad = set(self.methods) - set(METHODS)
        if bad:
            raise ValueError(f"unknown methods {sorted(bad)}; choose from {METHODS}")


# ----------------------------------------------------------------------------- methods
def _as_preds(dets) -> list[tuple]:
    return [(d.boxes, d.scores, d.labels) for d in dets]


def oracle_predictions(proposals, samples, k: int) -> list[tuple]:
    """Top-k proposals scored by their IoU with the best GT and labelled with its class, NMS 0.5."""
    out = []
    for p, s in zip(proposals, samples):
        p = p[np.argsort(-p[:, 4], kind="stable")[:k]]
        boxes = cxcywh_norm_to_xyxy(p[:, :4], s.width, s.height)
        if len(s.boxes) and len(p):
            iou = pairwise_iou(boxes, s.boxes)
            best = iou.argmax(1)
            score, labels = iou.max(1).astype(np.float32), np.asarray(s.labels)[best].astype(np.int64)
        else:
            score, labels = np.zeros(len(p), np.float32), np.zeros(len(p), np.int64)
        keep = nms(boxes, score, 0.5)
        out.append((boxes[keep], score[keep], labels[keep]))
    return out


def topk_recall(proposals, samples, k: int) -> float:
    """% of non-difficult GT doors covered (IoU >= 0.5, any class) by some top-k proposal."""
    hit = total = 0
    for p, s in zip(proposals, samples):
        keep = ~np.asarray(s.difficult, bool) if getattr(s, "difficult", None) is not None else np.ones(len(s.boxes), bool)
        total += int(keep.sum())
        if not len(p) or not keep.any():
            continue
        p = p[np.argsort(-p[:, 4], kind="stable")[:k]]
        iou = pairwise_iou(cxcywh_norm_to_xyxy(p[:, :4], s.width, s.height), s.boxes[keep])
        hit += int((iou.max(0) >= 0.5).sum())
    return 100.0 * hit / max(total, 1)


def _score(preds, test, threshold: float, recal: Scored | None, weights: np.ndarray) -> tuple[dict, Scored, np.ndarray]:
    m, scored = summary(preds, test, threshold, weights, recal)
    return m, scored, scored.map_full(weights)


# ------------------------------------------------------------------------- one environment
@dataclass
class _EnvRun:
    """One environment's frames and TaskNet proposals, and every method recorded on them."""

    cfg: YardstickConfig
    env: object
    pool: list
    test: list
    pool_props: list
    test_props: list
    weights: np.ndarray
    log: Log
    res: dict = field(default_factory=dict)
    boots: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    recal: Scored | None = None  # the reference every comparison is paired against
    recal_info: dict = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)

    def record(self, name: str, preds, threshold: float, seconds: float, recal_scored=None, **extra) -> Scored:
        m, scored, boot = _score(preds, self.test, threshold, recal_scored, self.weights)
        m.update(seconds=round(seconds, 1), **extra)
        self.res[name], self.boots[name] = m, boot
        self.log(f"    {name:<15} full {m['map_full']:5.1f} [{m['map_full_lo']:5.1f}, {m['map_full_hi']:5.1f}]"
                 + (f"  vs recal {m['vs_recal']:+5.1f} [{m['vs_recal_lo']:+5.1f}, {m['vs_recal_hi']:+5.1f}]" if "vs_recal" in m else "")
                 + f"  @thr {threshold:.2f}: mAP {m['map']:5.1f} TP {m['tp']:5.1f} FP {m['fp']:4.1f} BFD {m['bfd']:5.1f}"
                 + (f" (recal at that TP: BFD {m['bfd_recal_at_tp']:4.1f}; at that BFD: TP {m['tp_recal_at_bfd']:4.1f})"
                    if "bfd_recal_at_tp" in m else "") + f"  [{seconds:.0f} s]")
        return scored


def _prepare(env_name: str, cfg: YardstickConfig, tasknet, log: Log) -> _EnvRun:
    """Render (or load) the frames, split them into pool and test, and ask the TaskNet."""
    env = load_environment(env_name)
    samples = load_or_render(env, cfg.n_pool + cfg.n_test, cfg.seed, cfg.cache_dir, cfg.workers)
    order = np.random.default_rng(cfg.seed).permutation(len(samples))
    pool = [samples[i] for i in order[:cfg.n_pool]]
    test = [samples[i] for i in order[cfg.n_pool:]]
    props = tasknet.propose_topk([s.image for s in pool + test], cfg.k)
    weights = bootstrap_weights(sum(1 for s in test if len(s.boxes)), cfg.n_boot, cfg.seed)
    return _EnvRun(cfg, env, pool, test, props[:cfg.n_pool], props[cfg.n_pool:], weights, log)


def _run_recalibrated(run: _EnvRun) -> None:
    """The floor: the recalibrated TaskNet (always computed: every comparison is paired
    against it), and the paper's TaskNet at 0.75."""
    cfg = run.cfg
    t = time.monotonic()
    recal, run.recal_info = fit_recalibration(run.pool_props, run.pool, cfg.k)
    recal_preds = recalibrated_detections(run.test_props, [(s.width, s.height) for s in run.test], cfg.k, 0.5, recal.class_bias)
    run.recal = run.record("recalibrated", recal_preds, recal.threshold, time.monotonic() - t,
                           threshold_fitted=recal.threshold, class_bias=recal.class_bias)
    if "tasknet_075" in cfg.methods:
        base = _as_preds([tasknet_baseline(p, s.width, s.height, cfg.k, 0.5, 0.0) for p, s in zip(run.test_props, run.test)])
        run.record("tasknet_075", base, 0.75, 0.0, run.recal)


def _r2snet_inputs(run: _EnvRun, pretrained) -> dict:
    """BFNet features and the anchored head's inputs of the pool and the test frames."""
    # lazy: loads OpenCV, safetensors, torch and tqdm, which importing this module does not
    from r2snet.anchored import build_anchored_data
    from r2snet.training import build_data, compute_features

    t = time.monotonic()
    mcfg = pretrained.config
    pool_data, test_data = build_data(run.pool, run.pool_props, run.cfg.k, mcfg), build_data(run.test, run.test_props, run.cfg.k, mcfg)
    f_pool = compute_features(pretrained.bfnet, pool_data.images)
    f_pool_flip = compute_features(pretrained.bfnet, pool_data.images, flip=True)
    f_test = compute_features(pretrained.bfnet, test_data.images)
    run.timing["features"] = time.monotonic() - t
    return {"pool_data": pool_data, "test_data": test_data, "f_pool": f_pool, "f_pool_flip": f_pool_flip, "f_test": f_test,
            "a_pool": build_anchored_data(pretrained, pool_data, f_pool, f_pool_flip),
            "a_test": build_anchored_data(pretrained, test_data, f_test)}


def _run_tasknet_dual(run: _EnvRun, x: dict) -> None:
    """The TaskNet's proposals with the dual decoding and an untrained head (nothing learnt)."""
    # lazy: loads torch, which importing this module does not
    from r2snet.anchored import AnchoredHead, predict

    untrained = AnchoredHead()
    thr = Scored.of(predict(untrained, x["a_pool"]), run.pool).f1_threshold()
    run.record("tasknet_dual", predict(untrained, x["a_test"], operating_threshold=thr), thr, 0.0, run.recal)


def _run_anchored(run: _EnvRun, x: dict) -> None:
    """The shipped adapter on all of the pool and on a third of it."""
    # lazy: loads torch, which importing this module does not
    from r2snet.anchored import AnchoredTrainConfig, fit_anchored, predict

    cfg = run.cfg
    for name, n in (("anchored", cfg.n_pool), ("anchored_small", int(round(cfg.small_fraction * cfg.n_pool)))):
        if name not in cfg.methods:
            continue
        t = time.monotonic()
        head, info = fit_anchored(x["a_pool"].subset(range(n)), AnchoredTrainConfig(seed=cfg.seed))
        run.record(name, predict(head, x["a_test"], operating_threshold=info["threshold"]), info["threshold"],
                   time.monotonic() - t, run.recal, n_train=n, epochs=info["epochs"], cv_map_full=info.get("cv_map_full"))


def _run_r2snet(run: _EnvRun, pretrained, x: dict) -> None:
    """The paper's R2SNet adaptation on all of the pool (argmax decoding, rho_c 0.5)."""
    # lazy: loads torch, which importing this module does not
    from r2snet.training import R2STrainConfig, detections_from_outputs, predict_outputs, train_r2snet

    cfg = run.cfg
    t = time.monotonic()
    model = copy.deepcopy(pretrained)
    hist = train_r2snet(model, x["pool_data"], R2STrainConfig(epochs=cfg.r2snet_epochs, batch_size=16, seed=cfg.seed),
                        features=(x["f_pool"], x["f_pool_flip"]))
    dets = detections_from_outputs(x["test_data"], predict_outputs(model, x["test_data"], x["f_test"]),
                                   RefineConfig(k=cfg.k, conf_threshold=0.0))
    run.record("r2snet", _as_preds(dets), 0.5, time.monotonic() - t, run.recal, train_loss=[hist[0], hist[-1]])


def _run_finetuned(run: _EnvRun, tasknet) -> None:
    """TaskNets fine-tuned on the pool (head only; whole, about an adapter's budget) and the
    longer ceiling, each recalibrated on the pool."""
    # lazy: loads OpenCV, safetensors, torch and tqdm, which importing this module does not
    from cloud_tasknet.head_finetune import finetune_tasknet_head
    from cloud_tasknet.training import finetune_tasknet

    cfg = run.cfg
    for name in ("head_ft", "full_ft", "ceiling_ft"):
        if name not in cfg.methods:
            continue
        t = time.monotonic()
        if name == "head_ft":
            model = finetune_tasknet_head(tasknet.model, run.pool, cfg.head_ft_epochs, seed=cfg.seed)
        elif name == "full_ft":
            model = finetune_tasknet(cfg.tasknet, run.pool, cfg.full_ft_seconds, cfg.seed)
        else:
            extra = load_or_render(run.env, cfg.ceiling_frames, cfg.seed + 7919, cfg.cache_dir, cfg.workers)
            model = finetune_tasknet(cfg.tasknet, run.pool + extra, cfg.ceiling_seconds, cfg.seed)
        ft = ProposalModel(model, top_k=cfg.k)
        ft_pool, ft_test = ft.propose_topk([s.image for s in run.pool], cfg.k), ft.propose_topk([s.image for s in run.test], cfg.k)
        ft_recal, _ = fit_recalibration(ft_pool, run.pool, cfg.k)
        preds = recalibrated_detections(ft_test, [(s.width, s.height) for s in run.test], cfg.k, 0.5, ft_recal.class_bias)
        run.record(name, preds, ft_recal.threshold, time.monotonic() - t, run.recal)


def run_environment(env_name: str, cfg: YardstickConfig, tasknet, pretrained, log: Log = print) -> tuple[dict, dict]:
    """-> ({method: metrics} + "info", {method: bootstrap mAP samples [B]})."""
    run = _prepare(env_name, cfg, tasknet, log)
    _run_recalibrated(run)
    if {"tasknet_dual", "anchored", "anchored_small", "r2snet"} & set(cfg.methods):
        x = _r2snet_inputs(run, pretrained)
        if "tasknet_dual" in cfg.methods:
            _run_tasknet_dual(run, x)
        _run_anchored(run, x)
        if "r2snet" in cfg.methods:
            _run_r2snet(run, pretrained, x)
    _run_finetuned(run, tasknet)
    if "oracle" in cfg.methods:
        run.record("oracle", oracle_predictions(run.test_props, run.test, cfg.k), 0.5, 0.0, run.recal)
    run.res["info"] = {"n_pool": len(run.pool), "n_test": len(run.test), "n_test_with_doors": int(run.weights.shape[1]),
                       "topk_recall": topk_recall(run.test_props, run.test, cfg.k),
                       "recal_pool_map_full": run.recal_info["pool_map_full"],
                       "seconds": round(time.monotonic() - run.started, 1),
                       "timing": {k: round(v, 1) for k, v in run.timing.items()},
                       "environment_file": str(getattr(run.env, "source", "") or env_name)}
    log(f"    top-{cfg.k} recall ceiling {run.res['info']['topk_recall']:.1f} %  [{run.res['info']['seconds']:.0f} s]")
    return run.res, run.boots


# ---------------------------------------------------------------------------- all of it
def summarise(per_env: dict, boots: dict) -> dict:
    """Means over the target environments (all environments when none of them ran) with
    bootstrap intervals, the targets checked on them, and every other environment's targets
    on its own (an environment file never tuned on)."""
    targets_run = [e for e in per_env if e in TARGET_ENVIRONMENTS] or list(per_env)
    out = _summarise({e: per_env[e] for e in targets_run}, boots)
    out["mean_over"] = targets_run
    out["others"] = {e: _summarise({e: per_env[e]}, boots)["targets"] for e in per_env if e not in targets_run}
    return out


def _summarise(per_env: dict, boots: dict) -> dict:
    names = [m for m in METHODS if all(m in r for r in per_env.values())]
    mean = {}
    for m in names:
        rows = [per_env[e][m] for e in per_env]
        entry = {k: float(np.nanmean([r[k] for r in rows])) for k in ("map_full", "map", "tp", "fp", "bfd")}
        entry["map_full_lo"], entry["map_full_hi"] = mean_interval([boots[e][m] for e in per_env])
        if "vs_recal" in rows[0]:
            entry["vs_recal"] = float(np.nanmean([r["vs_recal"] for r in rows]))
            diffs = [boots[e][m] - boots[e]["recalibrated"] for e in per_env]
            entry["vs_recal_lo"], entry["vs_recal_hi"] = mean_interval(diffs)
            with np.errstate(all="ignore"):
                entry["bfd_recal_at_tp"] = float(np.nanmean([r["bfd_recal_at_tp"] for r in rows])) if any(
                    np.isfinite(r["bfd_recal_at_tp"]) for r in rows) else float("nan")
        mean[m] = entry
    targets = {}
    if "anchored" in mean:
        a, r = mean["anchored"], mean["recalibrated"]
        # the floor is the better of the recalibrated and the plain TaskNet over the full curve:
        # a class bias fitted on the pool can lower the full curve on unseen frames
        floor = max(r["map_full"], mean.get("tasknet_075", r)["map_full"])
        targets["mean full-curve mAP >= floor (recalibrated or plain TaskNet) + 5"] = {
            "value": a["map_full"], "floor": floor, "gain": a["map_full"] - floor, "met": a["map_full"] >= floor + 5}
        worse = [e for e, rr in per_env.items()
                 if rr["anchored"]["vs_recal_hi"] < 0 or ("tasknet_075" in rr and rr["anchored"]["map_full"] < rr["tasknet_075"]["map_full_lo"])]
        targets["not below the floor (outside the interval) on any environment"] = {"below_on": worse, "met": not worse}
        bfd_ok = [e for e, rr in per_env.items() if rr["anchored"]["bfd_ok"]]
        targets["BFD <= recalibrated's at the same TP rate, or TP higher at the same BFD"] = {
            "ok_on": bfd_ok, "met": len(bfd_ok) == len(per_env)}
        if "anchored_small" in mean:
            gain, gain_small = a["map_full"] - floor, mean["anchored_small"]["map_full"] - floor
            targets["25 % of the data reaches >= 85 % of the 75 % gain"] = {
                "gain": gain, "gain_small": gain_small, "met": gain > 0 and gain_small >= 0.85 * gain}
        if "tasknet_075" in mean:
            t = mean["tasknet_075"]["map"]
            targets["thresholded mAP >= 1.3x the TaskNet at 0.75"] = {"ratio": a["map"] / t if t else math.nan,
                                                                      "met": bool(t and a["map"] / t >= 1.3)}
        if "oracle" in mean:
            targets["gap to the oracle ceiling"] = {"oracle": mean["oracle"]["map_full"], "gap": mean["oracle"]["map_full"] - a["map_full"]}
        if "tasknet_dual" in mean:
            targets["of which the decoding alone (tasknet_dual - floor)"] = {"gain": mean["tasknet_dual"]["map_full"] - floor}
    return {"mean": mean, "targets": targets}


def run_yardstick(cfg: YardstickConfig, log: Log = print) -> dict:
    """Every environment -> the JSON document (also written to ``cfg.out``/yardstick.json)."""
    t0 = time.monotonic()
    envs = list(cfg.envs or TARGET_ENVIRONMENTS)
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    pretrained = load_pretrained(cfg.pretrained)
    per_env, boots = {}, {}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in envs:
        key = Path(name).stem if name.endswith(".json") else name
        log(f"  {key}:")
        per_env[key], boots[key] = run_environment(name, cfg, tasknet, pretrained, log)
        _write(out / "yardstick.json", {"config": asdict(cfg), "environments": per_env, "partial": True})
    np.savez_compressed(out / "yardstick_boot.npz", **{f"{e}/{m}": v for e, r in boots.items() for m, v in r.items()})
    doc = {"config": asdict(cfg), "environments": per_env, **summarise(per_env, boots),
           "tasknet": {"path": cfg.tasknet, "model_version": tasknet.model_version},
           "seconds": round(time.monotonic() - t0, 1)}
    _write(out / "yardstick.json", doc)
    for name, t in doc["targets"].items():
        log(f"  target: {name}: {t}")
    return doc


def load_run(folder: str | Path) -> tuple[dict, dict, dict]:
    """A finished run's (config, per-environment figures, bootstrap samples) from its folder."""
    folder = Path(folder)
    doc = json.loads((folder / "yardstick.json").read_text())
    boots: dict = {}
    with np.load(folder / "yardstick_boot.npz") as z:
        for key in z.files:
            env, method = key.split("/", 1)
            boots.setdefault(env, {})[method] = z[key]
    return doc["config"], doc["environments"], boots


def combine_runs(folders: list[str | Path], out: str | Path) -> dict:
    """Per-environment figures of several runs on the same frames (later runs override a
    method they also ran) -> one summarised document in ``out``/yardstick.json."""
    per_env: dict = {}
    boots: dict = {}
    configs = []
    for f in folders:
        cfg, envs, b = load_run(f)
        configs.append(cfg)
        for e, methods in envs.items():
            per_env.setdefault(e, {}).update({m: v for m, v in methods.items() if m != "info"})
            per_env[e]["info"] = methods.get("info", per_env[e].get("info"))
            boots.setdefault(e, {}).update(b.get(e, {}))
    doc = {"config": configs[0], "configs": configs, "combined_from": [str(f) for f in folders], "environments": per_env,
           **summarise(per_env, boots)}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _write(out / "yardstick.json", doc)
    (out / "yardstick.md").write_text(markdown(doc) + "\n")
    return doc


def _write(path: Path, doc: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=_json_default))
    tmp.replace(path)


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.bool_):
        return bool(v)
    return str(v)


def markdown(doc: dict) -> str:
    """The per-environment and mean table of a yardstick document."""
    envs = list(doc.get("mean_over") or doc["environments"])
    others = [e for e in doc["environments"] if e not in envs]
    lines = ["| method | " + " | ".join(envs) + " | mean [95 % CI] | mean vs recalibrated [95 % CI] | TP / FP / BFD (mean) |"
             + "".join(f" {e} (not in the mean) |" for e in others),
             "|---|" + "---|" * (len(envs) + 3 + len(others))]
    cell = lambda e, m: f"{doc['environments'][e][m]['map_full']:.1f}" if m in doc["environments"][e] else "-"  # noqa: E731
    for m, row in doc["mean"].items():
        cells = [cell(e, m) for e in envs]
        vs = (f"{row['vs_recal']:+.1f} [{row['vs_recal_lo']:+.1f}, {row['vs_recal_hi']:+.1f}]" if "vs_recal" in row and m != "recalibrated"
              else "-")
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {row['map_full']:.1f} [{row['map_full_lo']:.1f}, {row['map_full_hi']:.1f}] | {vs} | "
                     f"{row['tp']:.1f} / {row['fp']:.1f} / {row['bfd']:.1f} |" + "".join(f" {cell(e, m)} |" for e in others))
    return "\n".join(lines)
