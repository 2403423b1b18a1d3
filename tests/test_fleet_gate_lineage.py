"""A robot's uploads as dataset versions, and a gate its own uploads cannot poison (issues #20,
#21), through the worker against a real SQLite registry. The adaptation is a stand-in (as in
tests/test_fleet_worker.py): the detectors are keyed by a code in their adapter file, so the
union of datasets, the gate, the trusted frames and the registry's lineage run for real."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from safetensors.torch import load

from fleet.cli.main import main
from fleet.services.registry_access import open_registry
from fleet.services.upload_blobs import read_upload, store_upload
from fleet.services.worker import Worker, WorkerConfig, scored_on
from perception_common.samples import Sample, write_coco
from perception_common.yardstick import bootstrap_weights, paired_tp_at_bfd
from r2snet.adaptation import AdaptationResult

DOOR, BG = [2, 2, 20, 30], [24, 4, 38, 36]  # where the doors are; where a garbage upload puts "doors"
KEEPS_NOTHING = float(np.nextafter(1.0, 2.0))  # what Scored.f1_threshold() gives a detector fitted on garbage
# the stand-in detectors: code -> (box, label, operating threshold); HALF_GARBAGE: the door in
# frames whose first pixel is even, the background in the others (``_half_garbage``)
FINDS_DOORS, WRONG_CLASS, LEARNT_GARBAGE, BLIND, HALF_GARBAGE = 1, 2, 3, 4, 5
DETECTORS = {FINDS_DOORS: (DOOR, 0, 0.5), WRONG_CLASS: (DOOR, 1, 0.5), LEARNT_GARBAGE: (BG, 0, 0.5),
             BLIND: (DOOR, 0, KEEPS_NOTHING), HALF_GARBAGE: (None, 0, 0.5)}
KINDS = {2: "r2snet_anchored", 1: "recalibrated_tasknet"}


class _FakeTaskNet:
    def wait_for_responders(self, n=1, timeout_s=None):
        return ["fake"]

    def propose(self, image, k):
        return np.zeros((0, 7), np.float32), None

    def close(self):
        pass


# LOSES + m: finds every door, except in the frames marked 1..m (``_marked``): a detector a
# little worse than LOSES + m - 2 on those frames
LOSES, MARK = 100, 77


class _Detector:
    recalibration = None

    def __init__(self, code: int, kind: str):
        self.box, self.label, self.operating_threshold = DETECTORS[code] if code < LOSES else (DOOR, 0, 0.5)
        self.misses = code - LOSES if code >= LOSES else 0
        self.kind = kind

    def detect(self, image, proposals):
        if self.misses and int(image[1, 1, 1]) == MARK and 1 <= int(image[1, 1, 0]) <= self.misses:
            return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
        box = self.box or _half_garbage(image)
        return np.array([box], np.float32), np.array([0.9], np.float32), np.array([self.label])


def _half_garbage(image):
    return DOOR if int(image[0, 0, 0]) % 2 == 0 else BG


def _state(code: int, kind_code: int) -> dict:
    return {"adapter.kind": torch.tensor([kind_code]), "detector": torch.tensor([code])}


def _loader(data):
    state = load(bytes(data)) if isinstance(data, (bytes, bytearray)) else data
    return _Detector(int(state["detector"][0]), KINDS[int(state["adapter.kind"][0])])


def _adapt(adapter: int, fallback: int, seen: list):
    def adapt(samples, proposals_fn, cfg, progress, cancel, split=None):
        proposals_fn([s.image for s in samples])
        seen.append({"samples": samples, "split": split})
        return AdaptationResult(state_dict=_state(adapter, 2), metrics={}, config=cfg, seconds=0.0,
                                recalibrated_state=_state(fallback, 1))
    return adapt


@pytest.fixture
def store(tmp_path, migrated_registry):
    s = open_registry(migrated_registry(tmp_path / "reg.db"), str(tmp_path / "art"))
    s.ensure_robot("r1")
    yield s
    s.close()


def _upload(store, tmp_path, n: int, box=DOOR, seed=0, marks=None, n_boot=200):
    """Enqueue a job for an upload of ``n`` frames with one labelled box each; ``marks``: frame
    index -> its mark (``_Detector``), the other frames marked 0."""
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 255, (40, 40, 3), dtype=np.uint8) for _ in range(n)]
    if marks is not None:
        for i, im in enumerate(images):
            im[1, 1, :2] = marks.get(i, 0), MARK
    samples = [Sample(im, [box(im) if callable(box) else box], [0]) for im in images]
    folder = tmp_path / f"up{seed}"
    write_coco(samples, folder)
    return store.jobs.enqueue("r1", {**store_upload(store.artifacts, folder).payload(), "adaptation": {"n_boot": n_boot}})


def _run(store, session, adapter: int, fallback: int = WRONG_CLASS, train_on: str = "all", seen=None):
    cfg = WorkerConfig(worker_id="w1", lease_seconds=5.0, heartbeat_s=0.2, poll_s=0.1, max_jobs=1, train_on=train_on)
    Worker(cfg, session, store=store, tasknet=_FakeTaskNet(), adapt_fn=_adapt(adapter, fallback, [] if seen is None else seen),
           refiner_loader=_loader).run(threading.Event())
    return store.jobs.list("r1").items[0]


@pytest.mark.parametrize("learnt", [LEARNT_GARBAGE, BLIND], ids=["adapter-learnt-the-garbage", "adapter-blind"])
def test_a_garbage_second_upload_does_not_replace_the_champion(store, tmp_path, zenoh_session, learnt):
    _upload(store, tmp_path, 40)
    assert _run(store, zenoh_session, FINDS_DOORS).result["outcome"] == "champion"
    [d1] = store.datasets.of_robot("r1")
    assert d1.trusted_version == 1 and d1.n_heldout == 10
    # the garbage: every "door" on the background; what is fitted on it keeps nothing
    _upload(store, tmp_path, 40, box=BG, seed=1)
    job = _run(store, zenoh_session, learnt, fallback=BLIND)
    assert job.state == "succeeded" and job.result["outcome"] == "kept"
    champion = store.get_alias("r1", "champion")
    assert champion.version == 1 and champion.metrics["gate"]["figures"]["adapter"]["tp_at_bfd"] == 100.0
    gate = store.get_version("r1", 2).metrics["gate"]
    assert not gate["promote"] and "champion v1 stays" in gate["reason"]
    assert "keeps no detection" in gate["figures"]["floor"]["recalibrated"]  # threshold 1.0000000000000002
    assert gate["figures"]["trusted"]["n_images"] == 10
    assert store.datasets.of_robot("r1")[1].trusted_version is None  # the garbage earns no trust
    capsys_out = _show(store, tmp_path, "r1")
    assert "latest               r1/2 not promoted: champion v1 stays" in capsys_out


def test_the_gate_keeps_a_better_champion_against_a_worse_second_round(store, tmp_path, zenoh_session):
    _upload(store, tmp_path, 40)
    _run(store, zenoh_session, FINDS_DOORS)
    # half of the second upload's "doors" are on the background, and the adapter fitted on it
    # matches them: on its own share it beats the champion (which finds the real doors) ...
    _upload(store, tmp_path, 40, box=_half_garbage, seed=1)
    job = _run(store, zenoh_session, HALF_GARBAGE, train_on="latest")
    gate = job.result["metrics"]["gate"]
    assert gate["figures"]["adapter_vs_champion"]["wins"]
    # ... but on the trusted frames it puts a phantom door in half of them: the champion stays
    assert job.result["outcome"] == "kept" and store.get_alias("r1", "champion").version == 1
    assert gate["figures"]["floor"]["adapter"] is None  # refused as worse, not as blind
    trusted = gate["figures"]["trusted"]["adapter_vs_champion"]
    assert not trusted["holds"] and trusted["tp_at_bfd"]["hi"] < 0 and trusted["floor"] is None


def test_losses_within_the_noise_do_not_add_up_below_the_best_ever_champion(store, tmp_path, zenoh_session):
    """Each round's recalibrated TaskNet misses two more doors of the first upload's held-out
    frames than the champion it would replace: within the noise of that champion every time,
    but two rounds on beyond the noise of the best champion the robot had (v1)."""
    from r2snet.adaptation import AdaptationConfig, split_indices

    cfg = AdaptationConfig()
    heldout = split_indices(40, cfg.holdout, cfg.split_seed)[1]
    _upload(store, tmp_path, 40, marks={i: rank for rank, i in enumerate(heldout, 1)}, n_boot=1000)
    assert _run(store, zenoh_session, BLIND, fallback=LOSES).result["outcome"] == "champion"
    for rnd in (2, 3, 4):
        _upload(store, tmp_path, 40, seed=rnd, marks={}, n_boot=1000)
        _run(store, zenoh_session, BLIND, fallback=LOSES + 2 * (rnd - 1))
    jobs = {j.result["version"]: j.result for j in store.jobs.list("r1").items}
    assert jobs[2]["outcome"] == "champion"  # two doors fewer than v1: within the noise
    # the third round's is within the noise of v2 but not of v1: refused, and the reason says so
    assert jobs[3]["outcome"] == "kept" and "than the best-ever champion v1" in jobs[3]["reason"]
    trusted = jobs[3]["metrics"]["gate"]["figures"]["trusted"]
    assert trusted["recalibrated_vs_champion"]["holds"] and not trusted["recalibrated_vs_best_ever"]["holds"]
    assert trusted["best_ever"]["version"] == 1 and [c["version"] for c in trusted["former"]] == [1]
    champion = store.get_alias("r1", "champion")
    assert champion.version == 2 and jobs[4]["outcome"] == "kept"
    # on the trusted frames the robot has now, its detector is within the noise of every champion it had
    frames = [s for d in store.datasets.of_robot("r1") if d.trusted_version is not None
              for s in [read_upload(store.artifacts, {"upload_sha256": d.fingerprint})[i] for i in d.heldout]]
    had = {e.to_version for e in store.alias_history("r1", "champion")}
    weights = bootstrap_weights(len(frames), 1000, cfg.split_seed)
    running = scored_on(_loader(store.read_artifact(champion)), (frames, [None] * len(frames)), cfg)
    for v in had:
        other = scored_on(_loader(store.read_artifact(store.get_version("r1", v))), (frames, [None] * len(frames)), cfg)
        assert paired_tp_at_bfd(running.scored, other.scored, weights)["hi"] >= 0, f"worse than v{v} beyond the noise"
    assert "best-ever champion v1" in _show(store, tmp_path, "r1/3")


def test_a_blind_first_version_is_never_promoted(store, tmp_path, zenoh_session):
    _upload(store, tmp_path, 40)
    job = _run(store, zenoh_session, BLIND, fallback=BLIND)
    assert job.result["outcome"] == "kept" and "no detector clears the quality floor" in job.result["reason"]
    assert store.list_aliases("r1") == {}


def test_a_second_upload_is_a_dataset_version_and_the_job_trains_on_both(store, tmp_path, zenoh_session):
    _upload(store, tmp_path, 40)
    _run(store, zenoh_session, FINDS_DOORS)
    _upload(store, tmp_path, 20, seed=1)
    seen: list = []
    job = _run(store, zenoh_session, FINDS_DOORS, seen=seen)
    d1, d2 = store.datasets.of_robot("r1")
    assert d2.parent_id == d1.id and (d2.n_images, d2.n_heldout) == (20, 5) and d2.boxes_per_class == {"closed": 20, "open": 0}
    assert d2.fingerprint == store.jobs.get(job.id).payload["upload_sha256"] and d2.job_id == job.id
    [call] = seen
    train, test = call["split"]
    assert len(call["samples"]) == 60 and (len(train), len(test)) == (30 + 15, 10 + 5)
    assert {i + 40 for i in d2.heldout} <= set(test) and {i for i in d1.heldout} <= set(test)  # both held-out shares
    assert not set(train) & set(test)
    assert job.result["datasets"] == {"new": d2.id, "trained_on": [d1.id, d2.id], "n_train": 45, "n_test": 15,
                                      "n_trusted": 10, "skipped": []}
    assert [d.id for d in store.datasets.of_version("r1", 2)] == [d1.id, d2.id]
    out = _show(store, tmp_path, "r1/2")
    assert f"dataset              {d1.id} (first): {d1.fingerprint[:12]}, 40 images (closed 40, open 0), 10 held out, " \
           "trusted since v1" in out
    assert f"dataset              {d2.id} (parent {d1.id}): {d2.fingerprint[:12]}, 20 images" in out


def test_train_on_latest_trains_on_the_new_upload_and_still_judges_on_the_trusted_frames(store, tmp_path, zenoh_session):
    _upload(store, tmp_path, 40)
    _run(store, zenoh_session, FINDS_DOORS)
    _upload(store, tmp_path, 20, seed=1)
    seen: list = []
    job = _run(store, zenoh_session, FINDS_DOORS, train_on="latest", seen=seen)
    train, test = seen[0]["split"]
    assert len(seen[0]["samples"]) == 20 + 10 and (len(train), len(test)) == (15, 5)  # + the trusted frames, unused
    assert job.result["datasets"]["n_trusted"] == 10
    assert [d.n_images for d in store.datasets.of_version("r1", 2)] == [20]


def test_the_same_upload_twice_is_one_dataset(store, tmp_path, zenoh_session):
    for _ in range(2):
        _upload(store, tmp_path, 40)
        _run(store, zenoh_session, FINDS_DOORS)
    [d] = store.datasets.of_robot("r1")
    assert [x.id for x in store.datasets.of_version("r1", 2)] == [d.id]


def test_train_on_is_checked():
    from perception_common.config import ConfigError

    with pytest.raises(ConfigError, match="train_on"):
        WorkerConfig(train_on="last-0")


def _show(store, tmp_path, ref: str) -> str:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["registry", "show", ref, "--db", f"sqlite:///{tmp_path / 'reg.db'}", "--artifacts",
                     str(tmp_path / "art")]) == 0
    return out.getvalue()


def test_train_on_chooses_the_newest_datasets_and_always_the_new_one():
    from types import SimpleNamespace

    from fleet.services.lineage import chosen

    every = [SimpleNamespace(id=i) for i in (1, 2, 3, 4)]
    ids = lambda ds: [d.id for d in ds]  # noqa: E731
    assert ids(chosen(every, every[3], "all")) == [1, 2, 3, 4]
    assert ids(chosen(every, every[3], "latest")) == [4]
    assert ids(chosen(every, every[3], "last-2")) == [3, 4]
    assert ids(chosen(every, every[3], "last-9")) == [1, 2, 3, 4]
    assert ids(chosen(every, every[1], "last-2")) == [4, 2]  # the same frames again: the dataset recorded before


def test_a_resumed_job_records_the_lineage_and_the_trust(tmp_path, zenoh_session):
    from registry_fixtures import FakeClock

    from adapter_registry.opening import open_store

    clock = FakeClock()
    store = open_store(f"sqlite:///{tmp_path / 'reg.db'}", tmp_path / "art", clock=clock)
    store.ensure_robot("r1")
    job = _upload(store, tmp_path, 8)
    # what a worker killed between registering and linking leaves: the version, its metrics
    claimed = store.jobs.claim("dead-worker", lease_seconds=5)
    d = store.datasets.record("r1", claimed.payload["upload_sha256"], n_images=8, boxes_per_class={"closed": 8, "open": 0},
                              heldout=[0, 5], blobs=[], job_id=job.id)
    metrics = {"gate": {"promote": True, "reason": "adapter beats the recalibrated TaskNet"},
               "datasets": {"new": d.id, "trained_on": [d.id]}}
    store.register_version("r1", _adapter_bytes(), metrics=metrics, job_id=job.id)
    clock.advance(10)
    _run(store, zenoh_session, FINDS_DOORS)
    assert store.jobs.get(job.id).result["resumed"] is True
    assert store.datasets.of_version("r1", 1) == [store.datasets.of_robot("r1")[0]]
    assert store.datasets.of_robot("r1")[0].trusted_version == 1
    store.close()


def _adapter_bytes() -> bytes:
    from safetensors.torch import save

    return save(_state(FINDS_DOORS, 2))


def test_the_former_champions_are_a_bounded_window_plus_the_recorded_best_ever():
    from types import SimpleNamespace as NS

    from adapter_registry.errors import UnknownVersion
    from fleet.services.former_champions import former_champions

    moves = [1, 2, 3, 2, 4, 5, 6]  # v2 twice (a rollback); v3 was gc'd
    gate = {"figures": {"trusted": {"best_ever": {"version": 1}}}}
    champion = NS(version=6, metrics={"gate": gate})

    def get_version(robot, v):
        if v == 3:
            raise UnknownVersion(robot, v)
        return NS(version=v)

    store = NS(alias_history=lambda robot, alias: [NS(to_version=v) for v in [*moves, None]], get_version=get_version)
    assert [v.version for v in former_champions(store, "r1", champion, 3)] == [5, 4, 2, 1]
    assert [v.version for v in former_champions(store, "r1", champion, 9)] == [5, 4, 2, 1]  # 3 is gone
    assert [v.version for v in former_champions(store, "r1", champion, 0)] == [1]
    assert former_champions(store, "r1", None, 3) == []
