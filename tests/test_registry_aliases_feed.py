"""What the orchestrator's alias announcer (fleet/services/alias_announcer.py) and the robots'
signed ONNX need from the registry: every robot's alias moves after a given id, in order, and
gc keeping the ONNX a version names as long as the version."""
from __future__ import annotations

import pytest

from adapter_registry import errors

try:
    from registry_fixtures import clock, make_artifact, make_metrics, registry_url, store
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import clock, make_artifact, make_metrics, registry_url, store  # noqa: F401


def test_alias_events_after_an_id_cover_every_robot_in_order(store):
    for robot in ("r1", "r2"):
        store.ensure_robot(robot)
        for n in (1, 2):
            store.register_version(robot, make_artifact(n + (10 if robot == "r2" else 0)), metrics=make_metrics(0.5, 0.6))
    store.set_alias("r1", "champion", 1)
    first = store.alias_events_after(0)
    store.set_alias("r2", "champion", 2)
    store.set_alias("r1", "champion", 2)
    store.rollback("r1")
    later = store.alias_events_after(first[-1].id)
    assert [(e.robot_id, e.action, e.from_version, e.to_version) for e in later] == [
        ("r2", "set", None, 2), ("r1", "set", 1, 2), ("r1", "rollback", 2, 1)]
    assert [e.id for e in later] == sorted(e.id for e in later) and store.alias_events_after(later[-1].id) == []
    assert len(store.alias_events_after(0, limit=2)) == 2
    with pytest.raises(errors.InvalidInput):
        store.alias_events_after(-1)


def test_gc_keeps_a_versions_onnx_and_sweeps_it_with_the_version(store):
    store.ensure_robot("r1")
    onnx = store.artifacts.put(b"an exported graph")
    store.register_version("r1", make_artifact(1), metrics=make_metrics(0.5, 0.6),
                           config={"onnx": {"sha256": onnx.sha256, "size": onnx.size}})
    store.gc(keep_last=1, artifact_grace_s=0)
    assert store.artifacts.exists(onnx.sha256)  # named by a live version
    store.register_version("r1", make_artifact(2), metrics=make_metrics(0.5, 0.6))
    report = store.gc(keep_last=1, artifact_grace_s=0)
    assert report.deleted_versions == ["r1/1"] and not store.artifacts.exists(onnx.sha256)
