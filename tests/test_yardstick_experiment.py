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
