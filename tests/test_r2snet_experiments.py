"""Reporting of the experiments (tables, summary, plots) on a hand-built results document."""
from __future__ import annotations

import math
from dataclasses import asdict

from fleet.experiments.paper import (
    ExperimentConfig,
    markdown_tables,
    mean_over_envs,
    plots,
    protocol_split,
    quick_config,
    summary,
)


def _row(m, bfd):
    return {"map": m, "map_full": m + 10, "tp": 40.0, "fp": 5.0, "bfd": bfd}


def _doc():
    cfg = ExperimentConfig(fractions=(0.25, 0.75), ks=(10, 30), ablation_k=30)
    envs = {}
    for i, name in enumerate(["a", "b"]):
        r = {"tasknet_k10": _row(20 + i, 20), "tasknet_k30": _row(20 + i, 20), "r2s_k30_25": _row(25 + i, 12),
             "r2s_k30_75": _row(30 + i, 8), "r2s_k10_75": _row(22, 9), "ablation_relabel_k30": _row(24, 15),
             "ablation_relabel_rescore_k30": _row(29, 10), "head_ft_k30_75": _row(26, 14), "info": {"n_test": 50}}
        r["r2s_k30_75"]["expected"] = _row(31, 8)
        envs[name] = r
    doc = {"config": asdict(cfg), "environments": envs, "mean": mean_over_envs(envs)}
    doc["summary"] = summary(doc)
    return doc


def test_mean_and_summary():
    doc = _doc()
    assert doc["mean"]["r2s_k30_75"]["map"] == 30.5 and doc["mean"]["tasknet_k30"]["map"] == 20.5
    assert doc["mean"]["r2s_k30_75"]["expected"]["map"] == 31
    s = doc["summary"]
    assert "x1.49" in s["mean mAP tasknet_k30 -> r2s_k30_75"]
    assert s["environments where R2S beats the TaskNet (mAP)"].startswith("2/2")
    assert "(lower)" in s["mean BFD"]


def test_tables_and_plots(tmp_path):
    doc = _doc()
    md = markdown_tables(doc)
    assert "Table I" in md and "Fig. 4" in md and "Head ablation" in md
    assert "| R2S^30_75 | 30.0 / 40.0 / 40.0 / 5.0 / 8.0 | 31.0 / 41.0" in md
    assert "TaskNet head fine-tuned" in md
    paths = plots(doc, tmp_path)
    assert all(p.exists() and p.stat().st_size > 1000 for p in paths)


def test_quick_config_keeps_structure():
    q = quick_config(ExperimentConfig())
    assert q.n_per_env <= 200 and q.epochs <= 20 and 0.75 in q.fractions and 30 in q.ks
    assert not math.isnan(q.test_share)


def test_protocol_split_is_seeded_and_disjoint():
    pool, test = protocol_split(400, 0.25, seed=0)
    assert len(test) == 100 and len(pool) == 300
    assert not set(pool) & set(test) and set(pool) | set(test) == set(range(400))
    assert protocol_split(400, 0.25, seed=0) == (pool, test)
    assert pool != sorted(pool)  # shuffled, so the 25 / 50 / 75 % prefixes mix the whole pool
    assert protocol_split(400, 0.25, seed=1)[1] != test
