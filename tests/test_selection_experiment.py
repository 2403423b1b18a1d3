"""`fleet experiments selection` (fleet/experiments/selection.py) at a tiny scale: every arm is
fitted and scored, the gains are paired against the pool, and the document and its table are
written. The figures at this scale mean nothing; the coordinator runs the full experiment."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from fleet.cli.main import main
from fleet.experiments import selection
from fleet.experiments.selection import SelectionExperimentConfig, summarise_selection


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


def test_uncertainty_comes_from_the_round1_adapter_the_robot_runs(monkeypatch):
    """_choose scores each candidate by the detections of the round-1 adapter it is given (for
    anchored_image, its image branch's), published at that adapter's threshold: with no TaskNet
    detection, a frame's score is its published boxes, so the frames with the most come first."""
    n_pool, n_cand = 2, 6
    counts = [0, 3, 1, 5, 2, 4]  # published boxes of each candidate, all well above the threshold
    round1 = selection._Adapter(head=None, branch="branch", info={"threshold": 0.5, "decoding": "dual"})

    class Frame:
        width, height, boxes = 100, 100, np.zeros((0, 4))

    class Data:
        def subset(self, idx):
            return list(idx)

    def fake_predict(adapter, data, images, bcfg):
        assert adapter is round1 and list(images) == data  # the candidates' own images
        out = []
        for i in data:
            n = counts[i - n_pool]
            boxes = np.array([[10 * j, 0, 10 * j + 8, 8] for j in range(n)], np.float32).reshape(-1, 4)
            below = np.array([[0, 0, 5, 5]], np.float32)  # under the threshold: not published
            out.append((np.concatenate([boxes, below]), np.r_[np.full(n, 0.95), 0.2].astype(np.float32),
                        np.zeros(n + 1, np.int64)))
        return out

    monkeypatch.setattr(selection, "_predict", fake_predict)
    far = np.array([[0.5, 0.5, 0.1, 0.1, 0.05, 0.5, 0.5]], np.float32)  # a TaskNet proposal far below 0.75
    fr = selection._Frames(train=[Frame()] * (n_pool + n_cand), test=[], train_props=[far] * (n_pool + n_cand),
                           a_train=Data(), a_test=None, train_images=np.arange(n_pool + n_cand), test_images=None)
    cfg = SelectionExperimentConfig(n_pool=n_pool, n_candidates=n_cand, n_selected=3, n_random=3)
    adds = selection._choose(fr, cfg, 0, round1, None)
    assert adds["selected"] == [n_pool + 3, n_pool + 5, n_pool + 1]  # 5, 4 and 3 boxes
    assert len(set(adds["random"])) == 3 and adds["pool"] == []


def test_the_method_setting_names_the_worker_adapters():
    assert SelectionExperimentConfig().method == "anchored_image"  # the worker's default (r2snet/adaptation.py)
    with pytest.raises(ValueError, match="method"):
        SelectionExperimentConfig(method="r2snet")


def test_quick_keeps_the_comparison_and_the_adapter():
    for method in selection.ADAPTERS:
        q = selection.quick_selection_config(SelectionExperimentConfig(method=method, strategy="uncertainty+diverse"))
        assert (q.method, q.strategy, len(q.envs), len(q.seeds)) == (method, "uncertainty+diverse", 1, 1)
        assert q.n_random == 2 * q.n_selected and q.n_candidates >= q.n_random


_TINY = ["experiments", "selection", "--envs", "e2_wood_apartment", "--seeds", "0", "--n-pool", "8",
         "--n-candidates", "10", "--n-selected", "3", "--n-random", "6", "--n-test", "8", "--n-boot", "30", "--workers", "1"]


@pytest.mark.integration  # the experiment's trainings (~15 / ~6 CPU-s)
def test_the_default_adapter_runs_and_a_stopped_run_resumes(tmp_path, capsys):
    out, cache = tmp_path / "run", str(tmp_path / "cache")
    assert main([*_TINY, "--cache-dir", cache, "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    run = doc["runs"][0]
    assert run["info"]["method"] == "anchored_image" and doc["runs_read_back"] == 0
    for arm in ("pool", "selected", "random"):
        assert run[arm]["decoding"] in ("argmax", "dual") and "branch_epochs" in run[arm]
    assert (out / "runs" / "e2_wood_apartment_seed0.json").is_file()
    assert main([*_TINY, "--cache-dir", cache, "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["runs_read_back"] == 1 and again["runs"] == doc["runs"]
    assert again["selected_vs_random"] == doc["selected_vs_random"]
    # --stored-only summarises what is stored and names what is not
    assert main([*_TINY[:3], "e2_wood_apartment", "e1_dark_corridor", *_TINY[4:], "--cache-dir", cache, "--out", str(out),
                 "--stored-only", "--json"]) == 0
    partial = json.loads(capsys.readouterr().out)
    assert partial["runs"] == doc["runs"] and partial["missing"] == ["e1_dark_corridor seed 0"]
    assert "not run: e1_dark_corridor seed 0" in (out / "selection.md").read_text()
    assert main([*_TINY, "--n-test", "9", "--out", str(out), "--stored-only"]) == 2  # nothing stored with these
    # other settings: the stored run is not theirs
    cfg = SelectionExperimentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in doc["config"].items()})
    assert selection.load_stored_run(out, "e2_wood_apartment", 0, cfg) is not None
    assert selection.load_stored_run(out, "e2_wood_apartment", 0, replace(cfg, method="anchored")) is None
    assert selection.load_stored_run(out, "e2_wood_apartment", 0, replace(cfg, n_selected=4)) is None


@pytest.mark.integration  # the experiment's trainings (~15 / ~6 CPU-s)
def test_selection_experiment_command_at_a_tiny_scale(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main([*_TINY, "--method", "anchored", "--cache-dir", str(tmp_path / "cache"), "--out", str(out), "--json"])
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
