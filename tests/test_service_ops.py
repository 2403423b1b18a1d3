"""Operations: structured logs (--log-format json|text, one JSON object per event on stderr,
stdout left to command output) and the Prometheus metrics each service exposes (real HTTP
endpoint on 127.0.0.1, scraped and parsed here)."""
from __future__ import annotations

import io
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import pytest
from conftest import wait_until
from prometheus_client.parser import text_string_to_metric_families
from test_agent_no_tasknet import _frames
from test_fleet_worker import GOOD, _job, _worker
from test_responder import FakeModel, synthetic_frame

from cloud_tasknet.client import TaskNetClient, TaskNetError
from cloud_tasknet.responder import Responder, ResponderConfig
from fleet.cli.main import build_parser
from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.services.registry_access import open_registry
from fleet.services.supervisor import ROOT
from perception_common.runtime import child_processes, metrics
from perception_common.runtime.logs import configure_logging
from perception_common.transport import keys, wire
from perception_common.transport.zenoh_config import free_loopback_port
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig

_ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}  # the installed package: no PYTHONPATH needed


def scrape(endpoint) -> dict:
    """GET /metrics -> {(sample name, frozenset of labels): value}."""
    with urllib.request.urlopen(endpoint.url, timeout=10) as r:
        text = r.read().decode()
    return {(s.name, frozenset(s.labels.items())): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def value(samples: dict, name: str, **labels) -> float:
    return samples.get((name, frozenset(labels.items())), 0.0)


@pytest.fixture
def endpoint():
    ep = metrics.serve_metrics(free_loopback_port())
    yield ep
    ep.close()


@pytest.fixture
def restore_logging():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in handlers:
        root.addHandler(h)
    root.setLevel(level)


# -- logs ------------------------------------------------------------------------------------
def test_json_logs_are_one_object_per_event(restore_logging) -> None:
    out = io.StringIO()
    configure_logging("json", logging.INFO, service="worker", instance="w1", stream=out)
    log = logging.getLogger("fleet.services.worker")
    log.info("job %s done\nsecond line", 7, extra={"event": "job_done", "job_id": 7, "path": ROOT})
    log.debug("not shown at INFO")
    try:
        raise ValueError("boom")
    except ValueError:
        log.exception("failed")
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    first, second = (json.loads(line) for line in lines)
    assert first["message"] == "job 7 done\nsecond line" and first["level"] == "info"
    assert (first["event"], first["job_id"], first["service"], first["instance"]) == ("job_done", 7, "worker", "w1")
    assert first["logger"] == "fleet.services.worker" and first["ts"].endswith("+00:00")
    assert first["path"] == str(ROOT)  # not JSON: written as its str
    assert second["level"] == "error" and "ValueError: boom" in second["exc"]


def test_text_logs_and_bad_format(restore_logging) -> None:
    out = io.StringIO()
    configure_logging("text", logging.INFO, stream=out)
    logging.getLogger("x").warning("plain %s", "words")
    assert out.getvalue().rstrip().endswith("x WARNING plain words")
    with pytest.raises(ValueError, match="log format"):
        configure_logging("yaml")


@pytest.mark.parametrize("argv", [["router"], ["tasknet", "serve"], ["orchestrator"], ["worker"], ["agent"]])
def test_every_service_command_takes_the_ops_flags(argv) -> None:
    args = build_parser(argv[0]).parse_args(argv + ["--log-format", "json", "--metrics-port", "9464", "-v"])
    assert (args.log_format, args.metrics_port, args.metrics_host, args.verbose) == ("json", 9464, "127.0.0.1", True)
    defaults = build_parser(argv[0]).parse_args(argv)
    assert (defaults.log_format, defaults.metrics_port) == ("text", 0)  # no endpoint unless asked


def test_agent_process_keeps_stdout_for_its_summary(router_endpoint, tmp_path) -> None:
    """A real `fleet agent` (no TaskNet on the network: frames go out marked): stderr holds
    only JSON events, stdout only the command's summary line."""
    cmd = [sys.executable, "-m", "fleet", "agent", "--robot", "ops-bot", "--router", router_endpoint, "--source", "sim",
           "--environment", "house1", "--frames", "3", "--tasknet-startup-wait-s", "0", "--tasknet-timeout-s", "1",
           "--cache-dir", str(tmp_path / "cache"), "--log-format", "json"]
    p = child_processes.run(cmd, cwd=ROOT, env=_ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.splitlines() == [line for line in p.stdout.splitlines() if line.startswith("agent ops-bot: 3 frames")]
    assert len(p.stdout.splitlines()) == 1
    events = [json.loads(line) for line in p.stderr.splitlines()]  # every line is one JSON object
    assert any(e.get("event") == "running" and e["service"] == "agent" and e["instance"] == "ops-bot" for e in events)


def test_router_process_logs_json_and_serves_metrics_on_loopback() -> None:
    port, metrics_port = free_loopback_port(), free_loopback_port()
    proc = child_processes.spawn([sys.executable, "-m", "fleet", "router", "--listen", f"tcp/127.0.0.1:{port}", "--log-format", "json",
                                  "--metrics-port", str(metrics_port)], cwd=ROOT, env=_ENV,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        events = []
        for _ in range(50):  # bounded: the router logs two events before it is ready
            line = proc.stderr.readline()  # type: ignore[union-attr]
            if not line:
                break
            events.append(json.loads(line))
            if events[-1].get("event") == "ready":
                break
        assert events and events[-1]["event"] == "ready" and "listening" in events[-1]["message"], events
        assert any(e.get("event") == "metrics_endpoint" and e["url"] == f"http://127.0.0.1:{metrics_port}/metrics" for e in events)
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10) as r:
            assert "process_resident_memory_bytes" in r.read().decode()
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0 and out == ""
    assert json.loads(err.splitlines()[-1])["event"] == "stopped"


# -- metrics ---------------------------------------------------------------------------------
def test_metrics_cost_nothing_unless_served() -> None:
    """Without an endpoint the services never import prometheus-client, and counting is a no-op."""
    code = ("import sys; import robot_agent.agent, cloud_tasknet.responder, fleet.services.worker, fleet.services.orchestrator; "
            "from perception_common.runtime import metrics; metrics.FRAMES.labels('none').inc(); "
            "metrics.JOB_SECONDS.observe(1.0); metrics.watch_queue('q', lambda: 1)\n"
            "with metrics.REQUEST_SECONDS.labels('x').time(): pass\n"
            "print('prometheus_client' in sys.modules)")
    out = child_processes.run([sys.executable, "-c", code], cwd=ROOT, env=_ENV, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out


def test_endpoint_binds_loopback_and_port_zero_serves_nothing(endpoint) -> None:
    assert endpoint._server.server_address[0] == "127.0.0.1"
    assert metrics.serve_metrics(0) is None
    with pytest.raises(ValueError):
        metrics.serve_metrics(70000)


def _scrapes(endpoint) -> bool:
    try:
        return bool(scrape(endpoint))
    except OSError:  # refused while the endpoint's threads are all taken
        return False


@pytest.fixture
def quick_endpoint():
    """An endpoint that drops a silent connection after 0.5 s instead of serve_metrics' 5 s."""
    metrics.enable()
    ep = metrics.MetricsEndpoint("127.0.0.1", free_loopback_port(), timeout_s=0.5)
    yield ep
    ep.close()


def test_half_open_connections_hold_a_bounded_number_of_threads(quick_endpoint) -> None:
    """40 connections that send nothing: the endpoint keeps its fixed pool of threads (it
    used to start one per connection: 216 threads for 200), and serves scrapes again once they
    time out."""
    endpoint = quick_endpoint
    before = threading.active_count()
    conns = []
    try:
        for _ in range(40):
            conns.append(socket.create_connection((endpoint.host, endpoint.port), timeout=10))
            # pacing, not a wait for a result: a tight loop outruns the accept thread, the listen
            # backlog (5) fills and the next connect waits out a 1 s SYN retransmit (200
            # connections took ~30 s)
            time.sleep(0.005)
        # a scrape answered means the server has accepted (and dealt with) the 40 before it
        wait_until(lambda: _scrapes(endpoint), 60, "a scrape answered")
        assert threading.active_count() - before <= 5, threading.active_count() - before
    finally:
        for c in conns:
            c.close()


def test_a_connection_that_sends_nothing_is_closed_by_the_endpoint(quick_endpoint) -> None:
    with socket.create_connection((quick_endpoint.host, quick_endpoint.port), timeout=60) as c:
        assert c.recv(1) == b""  # the server hung up (its socket timeout), not our 60 s timeout


def test_responder_metrics(endpoint, open_session) -> None:
    before = scrape(endpoint)
    responder = Responder(open_session(), FakeModel(), ResponderConfig(responder_id="ops-r", max_k=50)).start()
    client = TaskNetClient(open_session(), timeout_s=5.0)
    try:
        client.wait_for_responders(1, 5)
        for i in range(3):
            client.propose(synthetic_frame(i), k=10)
        with pytest.raises(TaskNetError):
            client.propose(synthetic_frame(0), k=51)
        after = scrape(endpoint)
    finally:
        client.close()
        responder.stop()
    def delta(name, **labels):
        return value(after, name, **labels) - value(before, name, **labels)
    assert delta("fleet_request_seconds_count", operation="proposals") == 3
    assert delta("fleet_error_replies_total", operation="proposals", code="bad_k") == 1
    assert delta("fleet_wire_frames_total", direction="decoded", message="ProposalsRequest") >= 4
    assert delta("fleet_wire_frames_total", direction="encoded", message="ProposalsReply") >= 3
    assert ("fleet_queue_depth", frozenset({("queue", "tasknet_requests")})) in after


def test_orchestrator_metrics(endpoint, tmp_path, open_session, migrated_registry) -> None:
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"), status_poll_s=0.1)
    before = scrape(endpoint)
    orch = Orchestrator(cfg, open_session()).start()
    client = open_session()
    try:
        replies = []
        for _ in range(50):  # until the queryable has reached the router
            replies = list(client.get(keys.jobs("ops-bot"), payload=wire.encode(wire.JobStatusQuery("ops-bot")), timeout=2.0))
            if replies:
                break
        assert replies and replies[0].err is not None
        code = wire.decode(replies[0].err.payload.to_bytes(), wire.ErrorReply).code

        after = {}

        def counted() -> bool:
            after.update(scrape(endpoint))
            # >= 1: the metrics are process-wide, and another test's orchestrator may still answer
            return (value(after, "fleet_error_replies_total", operation="jobs", code=code)
                    - value(before, "fleet_error_replies_total", operation="jobs", code=code) >= 1
                    and value(after, "fleet_request_seconds_count", operation="jobs")
                    > value(before, "fleet_request_seconds_count", operation="jobs"))

        # the handler records its duration after the reply has left: it may land a moment later
        wait_until(counted, what="the jobs query counted in the metrics")
    finally:
        orch.stop()
    assert ("fleet_queue_depth", frozenset({("queue", "open_uploads")})) in after


def test_worker_metrics_count_jobs_and_gate_outcomes(endpoint, tmp_path, zenoh_session, migrated_registry) -> None:
    store = open_registry(migrated_registry(tmp_path / "reg.db"), str(tmp_path / "art"))
    try:
        before = scrape(endpoint)
        _job(store, tmp_path)
        _worker(store, zenoh_session, GOOD).run(threading.Event())  # beats the recalibrated TaskNet: champion
        _job(store, tmp_path)
        _worker(store, zenoh_session, GOOD).run(threading.Event())  # no better than the champion: kept
        after = scrape(endpoint)
    finally:
        store.close()
    def delta(name, **labels):
        return value(after, name, **labels) - value(before, name, **labels)
    assert delta("fleet_jobs_total", outcome="succeeded") == 2
    assert delta("fleet_gate_outcomes_total", outcome="champion") == 1
    assert delta("fleet_gate_outcomes_total", outcome="kept") == 1
    assert delta("fleet_job_seconds_count") == 2


def test_agent_metrics_count_frames_by_mode(endpoint, tmp_path, open_session, no_champion_yet) -> None:
    no_champion_yet("ops-agent")

    before = scrape(endpoint)
    cfg = AgentConfig(robot_id="ops-agent", k=5, cache_dir=str(tmp_path / "cache"), tasknet_timeout_s=1.0, tasknet_startup_wait_s=0)
    agent = Agent(cfg, open_session(), _frames(4)).start()
    try:
        agent.run()
    finally:
        agent.stop()
    after = scrape(endpoint)
    assert value(after, "fleet_frames_total", mode="none") - value(before, "fleet_frames_total", mode="none") == 4
    assert value(after, "fleet_request_seconds_count", operation="frame") - value(before, "fleet_request_seconds_count", operation="frame") == 4
    assert value(after, "fleet_error_replies_total", operation="proposals", code="no_responder") - \
        value(before, "fleet_error_replies_total", operation="proposals", code="no_responder") == 4
