"""The registry's dataset versions (adapter_registry/datasets.py): lineage of a robot's
uploads, idempotent records, trust marks, the datasets of a version, gc keeping their blobs."""
from __future__ import annotations

import pytest

from adapter_registry.errors import InvalidInput, NotFound, UnknownRobot, UnknownVersion
from adapter_registry.opening import open_store

try:
    from registry_fixtures import register, registry_url
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import register, registry_url  # noqa: F401

A, B = "a" * 64, "b" * 64


@pytest.fixture
def store(registry_url, tmp_path):
    with open_store(registry_url, tmp_path / "artifacts") as s:
        s.ensure_robot("r1")
        yield s


def _record(store, fingerprint, robot="r1", **kw):
    fields = {"n_images": 8, "boxes_per_class": {"closed": 5, "open": 3}, "heldout": [1, 6], "blobs": [fingerprint]}
    return store.datasets.record(robot, fingerprint, **{**fields, **kw})


def test_second_upload_records_its_parent_and_the_same_frames_are_one_dataset(store):
    d1 = _record(store, A, job_id=1)
    d2 = _record(store, B, n_images=4, heldout=[0], job_id=2)
    assert (d1.parent_id, d2.parent_id) == (None, d1.id)
    assert d2.n_images == 4 and d2.n_heldout == 1 and d2.boxes_per_class == {"closed": 5, "open": 3}
    assert _record(store, A, job_id=3) == d1  # the same content again: the dataset already there
    assert [d.id for d in store.datasets.of_robot("r1")] == [d1.id, d2.id]
    assert d1.to_dict()["fingerprint"] == A


def test_trust_is_kept_from_the_first_champion(store):
    d = _record(store, A)
    register(store, "r1", 1)
    register(store, "r1", 2)
    assert store.datasets.mark_trusted("r1", d.id, 1).trusted_version == 1
    assert store.datasets.mark_trusted("r1", d.id, 2).trusted_version == 1
    with pytest.raises(NotFound):
        store.datasets.mark_trusted("r1", d.id + 100, 1)


def test_a_version_lists_the_datasets_it_was_trained_on(store):
    d1, d2 = _record(store, A), _record(store, B)
    v = register(store, "r1", 1)
    store.datasets.link_version("r1", v.version, [d2.id, d1.id])
    store.datasets.link_version("r1", v.version, [d1.id])  # idempotent
    assert [d.fingerprint for d in store.datasets.of_version("r1", v.version)] == [A, B]
    assert store.datasets.of_version("r1", 99) == []
    with pytest.raises(UnknownVersion):
        store.datasets.link_version("r1", 99, [d1.id])
    store.ensure_robot("r2")
    other = _record(store, A, robot="r2")  # one robot's dataset is not another's
    with pytest.raises(NotFound):
        store.datasets.link_version("r1", v.version, [other.id])


@pytest.mark.parametrize("bad", [{"fingerprint": "xyz"}, {"n_images": -1}, {"heldout": [8]}, {"heldout": [1, 1]},
                                 {"blobs": ["../x"]}, {"boxes_per_class": {"closed": -2}}])
def test_bad_fields_are_refused(store, bad):
    fields = {"fingerprint": A, "n_images": 8, "boxes_per_class": {}, "heldout": [0], "blobs": []}
    fields.update(bad)
    with pytest.raises(InvalidInput):
        store.datasets.record("r1", fields.pop("fingerprint"), **fields)


def test_unknown_robot(store):
    with pytest.raises(UnknownRobot):
        _record(store, A, robot="nobody")
    with pytest.raises(UnknownRobot):
        store.datasets.of_robot("nobody")


def test_gc_keeps_the_blobs_of_a_dataset(store):
    blob = store.artifacts.put(b"an image of the first upload").sha256
    _record(store, A, blobs=[blob])
    store.gc(keep_last=1, artifact_grace_s=0.0)
    assert store.artifacts.get(blob) == b"an image of the first upload"
