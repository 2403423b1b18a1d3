"""`fleet experiments selection` (fleet/experiments/selection.py) at a tiny scale: every arm is
fitted and scored, the gains are paired against the pool, and the document and its table are
written. The figures at this scale mean nothing; the coordinator runs the full experiment."""
from __future__ import annotations

import json

import numpy as np

from fleet.cli.main import main
from fleet.experiments.selection import summarise_selection


def test_summary_pairs_the_arms_on_the_same_bootstrap_rows():
    rows = np.linspace(0, 1, 20)
    runs, boots = [], []
    for shift in (1.0, 3.0):
        runs.append({arm: {"tp_at_bfd": 50 + shift * g, "map_full": 40 + shift * g}
                     for arm, g in (("pool", 0), ("selected", 2), ("random", 1))})
        boots.append({f"{arm}/{m}": base + shift * g + rows for arm, g in (("pool", 0), ("selected", 2), ("random", 1))
                      for m, base in (("tp_at_bfd", 50), ("map_full", 40))})
    s = summarise_selection(runs, boots)
    v = s["selected_vs_random"]["tp_at_bfd"]
    assert v["diff"] == 2.0 and v["lo"] == v["hi"] == 2.0  # paired: the shared noise cancels
    assert s["gains_over_pool"]["random"]["map_full"]["diff"] == 2.0
    assert s["targets"]["selected gain >= random gain on TP@BFD and full-curve mAP (mean over runs)"]["met"]
    runs[0]["selected"]["map_full"] = 0.0
    assert summarise_selection(runs, boots)["targets"][next(iter(s["targets"]))]["runs_met"] == "1/2"


def test_selection_experiment_command_at_a_tiny_scale(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["experiments", "selection", "--envs", "e2_wood_apartment", "--seeds", "0", "--n-pool", "8",
               "--n-candidates", "10", "--n-selected", "3", "--n-random", "6", "--n-test", "8", "--n-boot", "30",
               "--workers", "1", "--cache-dir", str(tmp_path / "cache"), "--out", str(out), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    run = doc["runs"][0]
    assert [run[a]["n_train"] for a in ("pool", "selected", "random")] == [8, 11, 14]
    for arm in ("pool", "selected", "random"):
        assert 0 <= doc["mean"][arm]["tp_at_bfd"] <= 100 and 0 <= doc["mean"][arm]["map_full"] <= 100
        assert doc["mean"][arm]["tp_at_bfd_lo"] <= doc["mean"][arm]["tp_at_bfd"] + 1e-9
    assert set(doc["selected_vs_random"]) == {"tp_at_bfd", "map_full"}
    assert json.loads((out / "selection.json").read_text())["config"]["n_selected"] == 3
    assert "selected (+3)" in (out / "selection.md").read_text()
