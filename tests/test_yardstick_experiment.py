"""The yardstick experiment's summary, targets and table on hand-built per-environment figures."""

import json

import numpy as np
import pytest

from fleet.experiments.yardstick import combine_runs, markdown, oracle_predictions, summarise, topk_recall
from perception_common.samples import Sample


def _m(full, vs=None, bfd_ok=True, m=None):
    row = {"map_full": full, "map_full_lo": full - 3, "map_full_hi": full + 3, "map": m if m is not None else full - 10,
           "tp": 40.0, "fp": 5.0, "bfd": 4.0, "threshold": 0.3}
    if vs is not None:
        row.update(vs_recal=vs, vs_recal_lo=vs - 2, vs_recal_hi=vs + 2, bfd_recal_at_tp=4.0, tp_recal_at_bfd=40.0, bfd_ok=bfd_ok)
    return row


def _doc():
    per_env, boots = {}, {}
    for e, base in (("a", 40.0), ("b", 50.0)):
        per_env[e] = {"recalibrated": _m(base - 1), "tasknet_075": _m(base, 1.0, m=20.0), "tasknet_dual": _m(base + 8, 9.0),
                      "anchored": _m(base + 9, 10.0, m=30.0), "anchored_small": _m(base + 8.5, 9.5), "oracle": _m(90.0, 50.0)}
        boots[e] = {k: np.full(50, v["map_full"]) for k, v in per_env[e].items()}
    return per_env, boots


def test_summary_targets_use_the_better_floor():
    per_env, boots = _doc()
    s = summarise(per_env, boots)
    assert s["mean"]["anchored"]["map_full"] == 54.0 and s["mean"]["anchored"]["map_full_lo"] == 54.0
    t = s["targets"]
    floor = t["mean full-curve mAP >= floor (recalibrated or plain TaskNet) + 5"]
    assert floor["floor"] == 45.0 and floor["met"]  # the plain TaskNet (45) beats the recalibrated one (44)
    assert t["not below the floor (outside the interval) on any environment"]["met"]
    assert t["25 % of the data reaches >= 85 % of the 75 % gain"]["met"]
    assert t["thresholded mAP >= 1.3x the TaskNet at 0.75"]["ratio"] == pytest.approx(1.5)
    assert t["of which the decoding alone (tasknet_dual - floor)"]["gain"] == 8.0
    md = markdown({"environments": per_env, **s})
    assert "| anchored | 49.0 | 59.0 | 54.0 [54.0, 54.0]" in md


def test_ceilings_on_a_hand_case():
    s = Sample(np.zeros((100, 100, 3), np.uint8), np.array([[10, 10, 30, 50], [60, 10, 80, 50]], np.float32), np.array([0, 1]))
    # one proposal on the first door (wrong class, low conf), one on nothing
    p = np.array([[0.2, 0.3, 0.2, 0.4, 0.3, 0.1, 0.9], [0.9, 0.9, 0.1, 0.1, 0.8, 0.9, 0.1]], np.float32)
    assert topk_recall([p], [s], 30) == 50.0
    boxes, scores, labels = oracle_predictions([p], [s], 30)[0]
    assert labels[np.argmax(scores)] == 0 and scores.max() == pytest.approx(1.0)


def test_combine_runs_overrides_methods_and_keeps_others_out_of_the_mean(tmp_path):
    per_env, boots = _doc()
    per_env = {"e1_dark_corridor": per_env["a"], "x9_never_seen": per_env["b"]}
    boots = {"e1_dark_corridor": boots["a"], "x9_never_seen": boots["b"]}
    for name, tweak in (("run1", 0.0), ("run2", 1.0)):
        d = tmp_path / name
        d.mkdir()
        envs = {e: ({m: {**v, "map_full": v["map_full"] + tweak} for m, v in r.items() if m in ("anchored", "recalibrated")}
                    if tweak else r) for e, r in per_env.items()}
        (d / "yardstick.json").write_text(json.dumps({"config": {"n_pool": 300}, "environments": envs}))
        np.savez_compressed(d / "yardstick_boot.npz", **{f"{e}/{m}": v for e, r in boots.items() for m, v in r.items()})
    doc = combine_runs([tmp_path / "run1", tmp_path / "run2"], tmp_path / "out")
    assert doc["mean_over"] == ["e1_dark_corridor"] and set(doc["others"]) == {"x9_never_seen"}
    assert doc["environments"]["e1_dark_corridor"]["anchored"]["map_full"] == 50.0  # run2 overrides
    assert doc["environments"]["e1_dark_corridor"]["oracle"]["map_full"] == 90.0  # kept from run1
    assert (tmp_path / "out" / "yardstick.md").read_text().count("x9_never_seen (not in the mean)") == 1


def _curve(row: dict, tp: float, door: float = 70.0, acc: float = 75.0) -> dict:
    return {**row, "tp_at_bfd": tp, "tp_at_bfd_lo": tp - 4, "tp_at_bfd_hi": tp + 4, "door_ap": door, "class_accuracy": acc,
            "curve": {"bfd": [0.5, 8.0], "tp": [tp - 5, tp + 5]}}


def _curve_doc():
    """Two target environments with the operating-curve figures and their bootstrap rows."""
    per_env, boots = _doc()
    tp = {"recalibrated": 40.0, "tasknet_075": 42.0, "tasknet_dual": 41.0, "anchored": 39.0, "anchored_small": 38.0,
          "oracle": 90.0}
    rng = np.random.default_rng(0)
    for e in per_env:
        noise, door_noise = rng.normal(0, 1, 50), rng.normal(0, 2, 50)  # shared by every method: the pairing cancels it
        for m, v in tp.items():
            door = 72.0 if m == "tasknet_075" else 70.0
            per_env[e][m] = _curve(per_env[e][m], v, door=door)
            boots[e][f"{m}/tp_at_bfd"], boots[e][f"{m}/door_ap"] = v + noise, door + door_noise
    return per_env, boots


def test_summary_reports_the_operating_curve_and_its_floors():
    per_env, boots = _curve_doc()
    s = summarise(per_env, boots)
    a = s["mean"]["anchored"]
    assert a["tp_at_bfd"] == 39.0 and a["vs_recal_tp_at_bfd"] == pytest.approx(-1.0)
    assert a["vs_recal_tp_at_bfd_lo"] == pytest.approx(-1.0) and a["vs_recal_tp_at_bfd_hi"] == pytest.approx(-1.0)
    assert a["tp_at_bfd_lo"] < 39.0 < a["tp_at_bfd_hi"] and a["curve"] == {"bfd": [0.5, 8.0], "tp": [34.0, 44.0]}
    # the floor per metric: the best nothing-learnt detector on that metric
    assert s["floors"]["tp_at_bfd"] == {"method": "tasknet_075", "value": 42.0}
    assert s["floors"]["map_full"]["method"] == "tasknet_dual" and s["floors"]["door_ap"]["method"] == "tasknet_075"
    t = s["targets"]
    assert not t["mean TP@BFD >= recalibrated + 5, paired interval above 0"]["met"]
    # 3 points below the plain TaskNet on every resample of both environments
    assert t["TP@BFD not below the floor (outside the paired interval) on any environment"]["below_on"] == ["a", "b"]
    door = t["door AP no lower than the TaskNet's"]
    assert not door["met"]
    # 2 points below the TaskNet's door AP on every resample: the paired interval is that point
    assert (door["vs_tasknet_075_door_ap"], door["vs_tasknet_075_door_ap_lo"], door["vs_tasknet_075_door_ap_hi"]) == pytest.approx((-2, -2, -2))
    assert (a["vs_recal_door_ap"], a["vs_recal_door_ap_lo"], a["vs_recal_door_ap_hi"]) == pytest.approx((0, 0, 0))
    assert not t["class accuracy on found doors >= 85 % on the mean"]["met"]
    md = markdown({"environments": per_env, **s})
    assert "| anchored | 39.0 | 39.0 | 39.0 [" in md and "-1.0 [-1.0, -1.0] | 70.0 | +0.0 [+0.0, +0.0] | 75.0 |" in md
    assert "| anchored | 34.0 | 44.0 |" in md  # the mean curve
    assert "tp_at_bfd 42.0 (tasknet_075)" in md
    assert "| anchored | 49.0 | 59.0 | 54.0 [54.0, 54.0]" in md  # and the full-curve table


def test_class_accuracy_interval_per_environment_and_on_the_mean():
    """The mean's interval comes from the environments' bootstrap rows, row by row: rows
    spread evenly over 60..80 in one environment and 70..90 in the other give a mean spread
    over 65..85, whose 95 % interval is [65.5, 84.5]; the table and the target show it."""
    per_env, boots = _curve_doc()
    for e, (lo, acc) in zip(per_env, ((60.0, 70.0), (70.0, 80.0))):
        per_env[e]["anchored"] = {**per_env[e]["anchored"], "class_accuracy": acc}
        boots[e]["anchored/class_accuracy"] = np.linspace(lo, lo + 20.0, 1001)
    s = summarise(per_env, boots)
    a = s["mean"]["anchored"]
    assert (a["class_accuracy"], a["class_accuracy_lo"], a["class_accuracy_hi"]) == pytest.approx((75.0, 65.5, 84.5))
    assert "class_accuracy_lo" not in s["mean"]["recalibrated"]  # no rows recorded for it: no interval
    md = markdown({"environments": per_env, **s})
    assert "| 75.0 [65.5, 84.5] |" in md and "| recalibrated |" in md
    t = s["targets"]["class accuracy on found doors >= 85 % on the mean"]
    assert (t["value"], t["lo"], t["hi"]) == pytest.approx((75.0, 65.5, 84.5)) and not t["met"]


def test_curve_targets_judge_the_image_branch_adapter_and_its_third_of_the_pool():
    """With ``anchored_image`` in the run, the operating-curve targets are its own (not the
    plain head's), and ``anchored_image_small`` is held to 70 % of its TP@BFD gain."""
    per_env, boots = _curve_doc()
    for e in per_env:
        noise = boots[e]["recalibrated/tp_at_bfd"] - 40.0
        for m, tp, acc in (("anchored_image", 48.0, 86.0), ("anchored_image_small", 45.0, 80.0),
                           ("full_ft_dual", 47.0, 75.0)):
            per_env[e][m] = {**_curve(_m(60.0, 11.0), tp, door=73.0, acc=acc)}
            boots[e][m], boots[e][f"{m}/tp_at_bfd"] = np.full(50, 60.0), tp + noise
    t = summarise(per_env, boots)["targets"]
    assert t["mean TP@BFD >= recalibrated + 5, paired interval above 0"]["met"]  # 48 vs 40; the plain head has 39
    assert t["class accuracy on found doors >= 85 % on the mean"]["value"] == 86.0
    assert t["TP@BFD >= the whole TaskNet fine-tuned on the pool"] == {"value": 48.0, "full_ft": 47.0, "met": True}
    small = t["a third of the pool keeps >= 70 % of the TP@BFD gain"]
    assert small["gain"] == pytest.approx(8.0) and small["share"] == pytest.approx(5 / 8) and not small["met"]
    assert t["door AP no lower than the TaskNet's"]["met"]  # 73 against 72


def test_combine_keeps_the_curve_figures_and_older_runs_without_them(tmp_path):
    per_env, boots = _curve_doc()
    old_env, old_boots = _doc()
    for name, envs, b in (("old", old_env, old_boots), ("new", per_env, boots)):
        d = tmp_path / name
        d.mkdir()
        keep = ("oracle", "recalibrated") if name == "old" else tuple(per_env["a"])
        (d / "yardstick.json").write_text(json.dumps({"config": {}, "environments": {
            e: {m: v for m, v in r.items() if m in keep} for e, r in envs.items()}}))
        np.savez_compressed(d / "yardstick_boot.npz", **{f"{e}/{m}": v for e, r in b.items() for m, v in r.items()
                                                         if m.split("/")[0] in keep})
    # the older run's oracle has no curve figures; the newer one's override it
    doc = combine_runs([tmp_path / "old", tmp_path / "new"], tmp_path / "out")
    assert doc["mean"]["anchored"]["vs_recal_tp_at_bfd_lo"] == pytest.approx(-1.0)
    # a combined folder combines again, to the same figures
    again = combine_runs([tmp_path / "out"], tmp_path / "out_again")
    assert json.dumps(again["mean"], sort_keys=True) == json.dumps(doc["mean"], sort_keys=True)
    doc = combine_runs([tmp_path / "old"], tmp_path / "out_old")
    assert "tp_at_bfd" not in doc["mean"]["oracle"] and "TP@BFD" not in (tmp_path / "out_old" / "yardstick.md").read_text()


@pytest.mark.parametrize("methods", [("recalibrated", "recalibrated_dual", "tasknet_075", "tasknet_dual", "oracle")])
def test_run_environment_on_a_few_frames(tmp_path, methods):
    """The cheap methods end to end on 6 + 6 rendered frames: every figure is there."""
    from cloud_tasknet.inference import ProposalModel
    from fleet.experiments.yardstick import YardstickConfig, run_environment

    cfg = YardstickConfig(n_pool=6, n_test=6, n_boot=50, methods=methods, cache_dir=str(tmp_path), workers=1,
                          out=str(tmp_path / "out"))
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    res, boots = run_environment("e2_wood_apartment", cfg, tasknet, None, log=lambda _: None)
    assert set(methods) <= set(res) and res["info"]["fallback"]["chosen"] in ("recalibrated", "recalibrated_dual")
    for m in methods:
        r = res[m]
        assert 0 <= r["tp_at_bfd"] <= 100 and r["tp_at_bfd_lo"] <= r["tp_at_bfd"] + 1e-9 <= r["tp_at_bfd_hi"] + 2e-9
        assert len(r["curve"]["tp"]) == len(r["curve"]["bfd"]) and np.all(np.diff(r["curve"]["tp"]) >= 0)
        assert 0 <= r["door_ap"] <= 100 and boots[f"{m}/tp_at_bfd"].shape == (50,)
        assert ("vs_recal_tp_at_bfd" in r) == (m != "recalibrated")
        assert boots[f"{m}/class_accuracy"].shape == (50,)
        assert r["class_accuracy_lo"] <= r["class_accuracy"] + 1e-9 <= r["class_accuracy_hi"] + 2e-9
    assert res["oracle"]["class_accuracy"] == 100.0


@pytest.mark.integration  # the image-branch adapter's trainings (~8 CPU-s)
def test_anchored_image_on_a_few_frames(tmp_path):
    """The image-branch adapter end to end on 8 + 8 rendered frames: recorded with its choice
    of epochs and decoding (from the pool's cross-validation) and every curve figure."""
    from cloud_tasknet.inference import ProposalModel
    from fleet.experiments.yardstick import YardstickConfig, run_environment
    from r2snet.model import load_pretrained

    cfg = YardstickConfig(n_pool=8, n_test=8, n_boot=50, methods=("recalibrated", "anchored_image", "anchored_image_small"),
                          small_fraction=0.5, cache_dir=str(tmp_path), workers=1, out=str(tmp_path / "out"))
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    res, boots = run_environment("e2_wood_apartment", cfg, tasknet, load_pretrained(None), log=lambda _: None)
    for m, n_train in (("anchored_image", 8), ("anchored_image_small", 4)):
        r = res[m]
        assert r["epochs"] in (0, 5, 10, 15) and r["decoding"] in ("argmax", "dual") and len(r["cv_tp_at_bfd"]) == 12
        assert r["door_epochs"] in (0, r["epochs"])  # the door output's candidates: 5 and 10 epochs, or none
        assert 0 <= r["tp_at_bfd"] <= 100 and 0 <= r["class_accuracy"] <= 100 and "vs_recal_tp_at_bfd" in r
        assert r["n_train"] == n_train and boots[f"{m}/tp_at_bfd"].shape == (50,)
    assert "anchored" not in res
