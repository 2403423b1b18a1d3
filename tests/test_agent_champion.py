"""The registry's champion is what a robot runs (issue 21): a real orchestrator on a real SQLite
registry, the real agent over real Zenoh (plain TCP; the signed path is in
tests/test_security_attacks.py), a refiner loader that records what it loads.

- a promotion and then a rollback (`fleet registry rollback` moves the alias in the database
  only; the orchestrator announces the move) reach a running agent: it goes down to v1;
- after a restart the agent runs the champion, not the newer version in its cache;
- with no orchestrator it starts on its cache;
- an edited cached ONNX is refused at start and fetched again, and an ONNX whose bytes differ
  from the digest the orchestrator names is never loaded.

No test waits a fixed time: each waits for the condition it checks.
"""
from __future__ import annotations

import hashlib
import time
import types

import numpy as np
import pytest
from conditions import wait_for
from safetensors.numpy import save

from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from perception_common.transport import keys
from robot_agent.adapter_cache import AdapterCache, CachedAdapter
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig

ROBOT = "champ-bot"


class _NoTaskNet:
    def propose(self, image, k, deadline_s=None):
        raise RuntimeError("no TaskNet in this test")

    def close(self):
        pass


def _adapter(tag: str) -> bytes:
    return save({"w": np.arange(64, dtype=np.float32)}, metadata={"tag": tag})


@pytest.fixture
def orchestrator(tmp_path, router_endpoint, open_session, migrated_registry):
    cfg = OrchestratorConfig(router=router_endpoint, registry_url=migrated_registry(tmp_path / "registry.db"),
                             artifact_root=str(tmp_path / "artifacts"), upload_root=str(tmp_path / "uploads"),
                             status_poll_s=0.5, alias_poll_s=0.2)
    orch = Orchestrator(cfg, open_session()).start()
    probe = open_session()
    assert wait_for(lambda: list(probe.liveliness().get(keys.ORCHESTRATOR_PRESENCE, timeout=1.0)), 15)
    try:
        yield orch
    finally:
        orch.stop()


def _register(orch, tag: str, onnx: bytes | None = None):
    """A version as a worker registers it: the adapter, and its ONNX stored beside it."""
    orch.store.ensure_robot(ROBOT)
    config = {}
    if onnx is not None:
        info = orch.store.artifacts.put(onnx)
        config["onnx"] = {"sha256": info.sha256, "size": info.size}
    return orch.store.register_version(ROBOT, _adapter(tag), metrics={}, config=config)


def _agent(open_session, cache, loads, **overrides):
    cfg = AgentConfig(robot_id=ROBOT, cache_dir=str(cache), champion_resolve_s=2.0, **overrides)
    return Agent(cfg, open_session(), types.SimpleNamespace(close=lambda: None), tasknet=_NoTaskNet(),
                 refiner_loader=lambda data: loads.append(data) or object())


def _events(agent, name: str) -> list[dict]:
    return [e for e in agent.timeline.events() if e["event"] == name]


def test_a_rollback_reaches_a_running_agent_and_a_restart_keeps_it(orchestrator, open_session, tmp_path, monkeypatch):
    from robot_agent import adapter_updater

    fetched: list[int | None] = []  # the full fetches (a spy on the real function)
    real_fetch = adapter_updater.fetch_adapter
    monkeypatch.setattr(adapter_updater, "fetch_adapter", lambda *a, **kw: fetched.append(kw.get("version")) or real_fetch(*a, **kw))
    v1, v2 = _register(orchestrator, "one"), _register(orchestrator, "two")
    orchestrator.store.set_alias(ROBOT, "champion", v1.version)
    loads: list[bytes] = []
    agent = _agent(open_session, tmp_path / "cache", loads).start()
    try:
        assert wait_for(lambda: agent.adapters.slot.version == v1.version, 15), agent.adapters.fetch_errors
        orchestrator.store.set_alias(ROBOT, "champion", v2.version, reason="promoted by hand")
        assert wait_for(lambda: agent.adapters.slot.version == v2.version, 15), agent.adapters.fetch_errors
        assert fetched == [v1.version, v2.version]
        t = time.monotonic()
        orchestrator.store.rollback(ROBOT, reason="false positives")  # what `fleet registry rollback` does
        assert wait_for(lambda: agent.adapters.slot.version == v1.version, 15), agent.adapters.fetch_errors
        print(f"rollback to running v1: {time.monotonic() - t:.2f}s")
        moves = _events(agent, "champion_announced")
        assert {e["version"] for e in moves} >= {v2.version, v1.version}  # the orchestrator announced both moves
    finally:
        agent.stop()
    # v1 was still loaded: swapped back without fetching it again (its files kept in the cache)
    assert fetched == [v1.version, v2.version] and loads.count(_adapter("one")) == 1
    assert agent.adapters.cache.load().version == v1.version
    # the cache holds v2 again (say an older agent wrote it), the champion is v1: a restart runs v1
    agent.adapters.cache.store(CachedAdapter(v2.version, v2.artifact_sha256, _adapter("two")))
    again = _agent(open_session, tmp_path / "cache", loads).start()
    try:
        assert [e["version"] for e in _events(again, "cached_adapter_stale")] == [v2.version]
        assert not _events(again, "cached_adapter")
        assert wait_for(lambda: again.adapters.slot.version == v1.version, 15), again.adapters.fetch_errors
    finally:
        again.stop()
    assert loads[-1] == _adapter("one")


def test_without_an_orchestrator_the_agent_starts_on_its_cache(router_endpoint, open_session, tmp_path):
    data = _adapter("cached")
    AdapterCache(tmp_path / "cache" / ROBOT).store(CachedAdapter(3, hashlib.sha256(data).hexdigest(), data))
    loads: list[bytes] = []
    agent = _agent(open_session, tmp_path / "cache", loads).start()
    try:
        assert agent.adapters.slot.version == 3 and loads == [data]
        assert [e["why"] for e in _events(agent, "cached_adapter")] == ["champion unresolved (unreachable)"]
    finally:
        agent.stop()


def test_an_edited_cached_onnx_is_refused_and_fetched_again(orchestrator, open_session, tmp_path):
    onnx = b"an ONNX file as the worker exported it" * 100
    ver = _register(orchestrator, "with-onnx", onnx)
    orchestrator.store.set_alias(ROBOT, "champion", ver.version)
    loads: list[bytes] = []
    agent = _agent(open_session, tmp_path / "cache", loads, refiner="onnx").start()
    try:
        assert wait_for(lambda: agent.adapters.slot.version == ver.version, 15), agent.adapters.fetch_errors
    finally:
        agent.stop()
    cached = agent.adapters.cache.onnx_path(hashlib.sha256(onnx).hexdigest())
    assert cached.read_bytes() == onnx
    cached.write_bytes(onnx.replace(b"worker", b"intruder"))  # same size, other content
    again = _agent(open_session, tmp_path / "cache", loads, refiner="onnx").start()
    try:
        assert [e["reason"] for e in _events(again, "adapter_refused")] == ["onnx_digest"]
        assert not _events(again, "cached_adapter")
        assert wait_for(lambda: again.adapters.slot.version == ver.version, 15), again.adapters.fetch_errors
        assert _events(again, "adapter_ready")  # fetched again, not loaded from the edited file
    finally:
        again.stop()
    assert cached.read_bytes() == onnx


def test_an_onnx_that_differs_from_its_digest_is_never_loaded(orchestrator, open_session, tmp_path):
    """The orchestrator serves ONNX bytes that are not the ones the version names (a damaged
    blob): the artifact store refuses them, and the agent installs nothing."""
    onnx = b"the exported graph" * 100
    ver = _register(orchestrator, "damaged-onnx", onnx)
    orchestrator.store.set_alias(ROBOT, "champion", ver.version)
    blob = orchestrator.store.artifacts.path(hashlib.sha256(onnx).hexdigest())
    blob.chmod(0o644)
    blob.write_bytes(b"x" * len(onnx))
    loads: list[bytes] = []
    agent = _agent(open_session, tmp_path / "cache", loads, refiner="onnx").start()
    try:
        assert wait_for(lambda: agent.adapters.fetch_error_count > 0, 15)
        assert agent.adapters.slot.version is None and loads == []
    finally:
        agent.stop()
