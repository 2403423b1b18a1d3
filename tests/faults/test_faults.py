"""Fault injection on a real fleet (tests/faults/fleet_harness.py: every component a real
process on loopback, one SQLite registry): SIGKILL a worker in both windows of a job, the TaskNet
responder, the router and the orchestrator, and a robot agent, and check that the fleet recovers;
and roll a champion back under a running agent (`fleet registry rollback`), then restart it,
and one robot flooding the TaskNet responder while another keeps its frames.

Behind the ``faults`` marker, out of the default suite: ``make faults`` (a few minutes on 2
cores). No wall-clock asserts: every wait is a condition polled up to a generous bound.
"""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from fleet_harness import R2SNET_WEIGHTS, Fleet, until
from flood_load import Flooder, large_png_request, rss_mb, small_frame_request
from tasknet_fakes import simulated_frame
from upload_tricks import coco_files, flat_png, noise_jpeg

from perception_common.transport import keys, wire
from perception_common.transport.bundle import bundle_from_files
from robot_agent.onboarding import OnboardingClient, OnboardingError

pytestmark = [pytest.mark.faults, pytest.mark.timeout(600)]


@pytest.fixture
def fleet(tmp_path):
    f = Fleet(tmp_path)
    try:
        yield f
    finally:
        f.close()


class Detections:
    """Every Detections message of one robot, as received."""

    def __init__(self, session, robot: str):
        self.items: list[wire.Detections] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.detections(robot), self._on)

    def _on(self, sample) -> None:
        d = wire.decode(sample.payload.to_bytes(), wire.Detections)
        with self._lock:
            self.items.append(d)

    def since(self, n: int) -> list[wire.Detections]:
        with self._lock:
            return self.items[n:]

    def count(self) -> int:
        with self._lock:
            return len(self.items)


# -- workers ----------------------------------------------------------------------------------
def _kill_worker_at(fleet, point: str, robot: str):
    """Onboard ``robot`` with one worker held at fault point ``point``; SIGKILL it there.
    -> the OnboardResult."""
    fleet.start_router()
    fleet.start_responder()
    fleet.start_orchestrator()
    w1 = fleet.start_worker("w1", pause_at=point)
    res = fleet.onboard(fleet.session(), robot)
    fleet.sup.wait_for_line(w1, f"fault point {point} reached", 240)
    fleet.kill(w1)
    return res


def test_worker_killed_after_claiming_is_reclaimed_once(fleet):
    res = _kill_worker_at(fleet, "worker.claimed", "bot-a")
    [job] = fleet.jobs("bot-a")
    assert job.id == res.job_id and job.state == "running" and job.attempts == 1
    assert fleet.versions("bot-a") == []
    fleet.start_worker("w2")
    job = fleet.wait_job_done("bot-a")
    assert job.state == "succeeded" and job.attempts == 2 and job.worker_id == "w2", job.error
    [version] = fleet.versions("bot-a")
    assert version.job_id == job.id and job.result["version"] == version.version


def test_worker_killed_after_registering_completes_that_version(fleet):
    res = _kill_worker_at(fleet, "worker.registered", "bot-b")
    [registered] = fleet.versions("bot-b")
    [job] = fleet.jobs("bot-b")
    assert registered.job_id == job.id == res.job_id and job.state == "running"
    w2 = fleet.start_worker("w2")
    job = fleet.wait_job_done("bot-b")
    assert job.state == "succeeded" and job.attempts == 2 and job.worker_id == "w2", job.error
    assert job.result["version"] == registered.version and job.result["resumed"] is True
    assert [v.version for v in fleet.versions("bot-b")] == [registered.version]  # exactly one version
    assert f"already registered version {registered.version}" in fleet.log(w2)


# -- TaskNet responder ------------------------------------------------------------------------
def test_responder_killed_agent_keeps_its_frames_and_recovers(fleet):
    fleet.start_router()
    tn = fleet.start_responder("tasknet")
    det = Detections(fleet.session(), "bot-r")
    agent = fleet.start_agent("bot-r", fps=5.0)
    until(lambda: sum(d.tasknet_error is None for d in det.since(0)) >= 3, 60, "frames with TaskNet")
    fleet.kill(tn)
    n = det.count()
    # frames keep coming during the outage, each marked no-TaskNet (the one in flight may time out)
    until(lambda: sum(d.tasknet_error == "no_responder" for d in det.since(n)) >= 10, 60, "marked outage frames")
    assert all(d.mode == "none" and d.tasknet_error in ("no_responder", "timeout", "no_reply", "deadline") for d in det.since(n))
    fleet.start_responder("tasknet2")
    m = det.count()
    until(lambda: sum(d.tasknet_error is None and d.mode == "tasknet" for d in det.since(m)) >= 3, 60,
          "frames with the new responder")
    assert agent.proc.poll() is None


# -- one robot floods the TaskNet ---------------------------------------------------------------
FLOOD_PHASE_S = 15.0  # small frames, then the largest images the caps accept: 30 s in all
CALM_FPS = 2.0


def test_a_flooding_robot_gets_busy_another_keeps_its_frames_and_memory_comes_back(fleet):
    """bot-flood asks as fast as the responder answers (32 small queries out at once, then 48
    4096x4096 PNGs at k=1000), bounded in time and count; bot-calm, a real agent at 2 fps, gets
    at least 99 % of its frames answered within their deadline at its normal rate; the flood is
    refused busy and logged; the responder's RSS comes back within 10 % of its pre-flood value.
    The responder runs its default two dispatchers (one torch thread each)."""
    fleet.start_router()
    tn = fleet.start_responder("tasknet", workers=2)
    det = Detections(fleet.session(), "bot-calm")
    fleet.start_agent("bot-calm", fps=CALM_FPS)
    until(lambda: sum(d.tasknet_error is None for d in det.since(0)) >= 6, 120, "bot-calm's frames with TaskNet")
    before = rss_mb(tn.proc.pid)
    session = fleet.session()
    n0, t0, wall0 = det.count(), time.monotonic(), time.time()
    frame = simulated_frame(7)
    small = Flooder(session, "tasknet", "bot-flood", small_frame_request(frame), outstanding=32).run(FLOOD_PHASE_S, 20_000)
    large_from = time.monotonic() - t0
    large = Flooder(session, "tasknet", "bot-flood", large_png_request(frame), outstanding=48).run(FLOOD_PHASE_S, 8_000)
    window_s, frames = time.monotonic() - t0, det.since(n0)
    peak = rss_mb(tn.proc.pid, "VmHWM")
    answered = sum(d.tasknet_error is None for d in frames)
    figures = {"small": small.as_dict(), "large": large.as_dict(), "calm_frames": len(frames), "calm_answered": answered,
               "calm_errors": sorted({d.tasknet_error for d in frames if d.tasknet_error}), "rss_before_mb": round(before),
               "rss_peak_mb": round(peak), "large_from_s": round(large_from, 1),
               "calm_missed_at_s": [round(d.stamp - wall0, 1) for d in frames if d.tasknet_error]}
    print("flood figures:", figures)
    assert small.busy > 0 and large.busy > 0 and small.answered > 0 and large.answered > 0, figures
    assert answered >= 0.99 * len(frames), figures
    assert len(frames) >= 0.9 * CALM_FPS * window_s, figures  # its normal rate, all the while
    assert "caller bot-flood refused busy" in fleet.log(tn)
    until(lambda: rss_mb(tn.proc.pid) <= 1.1 * before, 60, f"the responder's RSS back within 10 % of {before:.0f} MB")
    print("flood figures: rss_after_mb", round(rss_mb(tn.proc.pid)))


# -- router -----------------------------------------------------------------------------------
def test_every_component_recovers_after_a_router_restart(fleet):
    router = fleet.start_router()
    fleet.start_responder()
    fleet.start_orchestrator()
    fleet.start_worker("w1")
    agent = fleet.start_agent("bot-x", fps=5.0)
    before = fleet.session()
    det = Detections(before, "bot-x")
    until(lambda: sum(d.tasknet_error is None for d in det.since(0)) >= 2, 60, "frames before the restart")
    fleet.kill(router)
    fleet.start_router("router2")  # same endpoint
    s = fleet.session()
    until(lambda: fleet.presence(s, keys.TASKNET_PRESENCE_PATTERN), 60, "the responder back on the router")
    until(lambda: fleet.presence(s, keys.ORCHESTRATOR_PRESENCE), 60, "the orchestrator back on the router")
    after = Detections(s, "bot-x")
    until(lambda: sum(d.tasknet_error is None for d in after.since(0)) >= 3, 60, "the agent's frames with TaskNet")
    res = fleet.onboard(s, "bot-y")  # orchestrator and worker recovered too
    job = fleet.wait_job_done("bot-y")
    assert job.id == res.job_id and job.state == "succeeded", job.error
    assert len(fleet.versions("bot-y")) == 1
    assert agent.proc.poll() is None and not fleet.sup.dead({"tasknet", "orchestrator", "w1"})


# -- orchestrator -----------------------------------------------------------------------------
def test_orchestrator_killed_mid_upload_registers_nothing_and_its_restart_cleans_staging(fleet):
    fleet.start_router()
    orch = fleet.start_orchestrator()
    s = fleet.session()
    samples = fleet.samples(16)

    def kill_at_chunk(done: int, total: int) -> None:
        if done == 3 and orch.proc.poll() is None:
            fleet.kill(orch)

    with pytest.raises(OnboardingError) as e:
        fleet.onboard(s, "bot-u", samples, chunk_size=32 * 1024, progress=kill_at_chunk)
    assert e.value.code == "unreachable"
    assert fleet.jobs("bot-u") == [] and fleet.versions("bot-u") == []
    assert not (fleet.upload_root / "bot-u").exists()  # nothing committed
    assert list((fleet.upload_root / ".staging").iterdir())  # the half upload it left
    orch2 = fleet.start_orchestrator("orchestrator2")
    assert "removed stale staging data of 1 upload(s)" in fleet.log(orch2)
    assert list((fleet.upload_root / ".staging").iterdir()) == []
    until(lambda: fleet.presence(s, keys.ORCHESTRATOR_PRESENCE), 30, "the new orchestrator")
    res = fleet.onboard(s, "bot-u", samples, chunk_size=32 * 1024)
    assert [j.id for j in fleet.jobs("bot-u")] == [res.job_id]  # exactly one job, the new upload's


# -- uploads ----------------------------------------------------------------------------------
def _peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmHWM for {pid}")


def test_upload_amplification_is_refused_and_the_largest_images_still_adapt(fleet):
    """Upload amplification (issue #21): 61 COCO entries naming one 60 KB PNG of 4096 x 4096 (1 G
    pixels to decode) are refused at the commit; an upload of the largest images the caps accept,
    each named several times (a 6.5 MiB JPEG whose re-encoded copy would be over the responder's
    cap, and the flat PNG), with ordinary frames, is stored as uploaded and its job runs to the
    end on a worker whose peak RSS stays under 1 GB."""
    fleet.start_router()
    fleet.start_responder()
    fleet.start_orchestrator()
    worker = fleet.start_worker("w1", None, 4.0, "--tasknet-timeout-s", "120")  # 4096 x 4096 decodes on a loaded machine
    s = fleet.session()
    png = flat_png()
    with pytest.raises(OnboardingError) as e:
        OnboardingClient(s, "bot-amp", timeout_s=300).upload_bundle(*bundle_from_files(coco_files({"flat.png": (png, 61)}), "coco"))
    assert e.value.code == "too_large" and "each reference to a file counted" in e.value.message
    assert fleet.jobs("bot-amp") == []
    files = coco_files({"flat.png": (png, 4), "noise.jpg": (noise_jpeg(), 4)}, samples=fleet.samples(12))
    res = OnboardingClient(s, "bot-amp", timeout_s=300).upload_bundle(*bundle_from_files(files, "coco"))
    assert res.n_samples == 20
    job = fleet.wait_job_done("bot-amp", 400)
    assert job.state == "succeeded", job.error
    assert _peak_rss_mb(worker.proc.pid) < 1024


# -- robot agent ------------------------------------------------------------------------------
def test_restarted_agent_comes_back_on_its_cached_adapter(fleet):
    fleet.start_router()
    fleet.start_responder()
    orch = fleet.start_orchestrator()
    fleet.store.ensure_robot("bot-c")
    champion = fleet.store.register_version("bot-c", R2SNET_WEIGHTS.read_bytes(),
                                            metrics={"tasknet": {"map": 1.0}, "adapted": {"map": 2.0}})
    fleet.store.set_alias("bot-c", "champion", champion.version)
    first = fleet.start_agent("bot-c-1", robot="bot-c")
    fleet.sup.wait_for_line(first, f"adapter v{champion.version} fetched and verified", 120)
    fleet.kill(first)
    fleet.kill(orch)  # the restarted agent cannot fetch: only its cache can give it the adapter
    s = fleet.session()
    det = Detections(s, "bot-c")
    second = fleet.start_agent("bot-c-2", robot="bot-c")
    assert f"loaded cached adapter v{champion.version}" in fleet.log(second)
    until(lambda: sum(d.mode == "adapted" and d.adapter_version == champion.version for d in det.since(0)) >= 3, 120,
          "frames refined by the cached adapter")


# -- rollback ---------------------------------------------------------------------------------
def _weights_tagged(tag: str) -> bytes:
    """The pre-trained R2SNet as an adapter, made distinct per ``tag`` (its metadata)."""
    from safetensors.numpy import load, save

    return save(load(R2SNET_WEIGHTS.read_bytes()), metadata={"tag": tag})


def test_a_rollback_reaches_the_running_agent_and_survives_its_restart(fleet):
    """Promote v2 over v1 under a running agent, roll back with `fleet registry rollback` (which
    moves the alias in the database only; the orchestrator announces the move): the agent runs
    v1 again, and after a SIGKILL and a restart it still runs v1."""
    fleet.start_router()
    fleet.start_responder()
    fleet.start_orchestrator()
    fleet.store.ensure_robot("bot-rb")
    v1, v2 = (fleet.store.register_version("bot-rb", _weights_tagged(t), metrics={}) for t in ("one", "two"))
    fleet.store.set_alias("bot-rb", "champion", v1.version)
    det = Detections(fleet.session(), "bot-rb")

    def running(version: int, since: int) -> bool:
        return sum(d.mode == "adapted" and d.adapter_version == version for d in det.since(since)) >= 2

    agent = fleet.start_agent("bot-rb-1", robot="bot-rb", fps=8.0)
    until(lambda: running(v1.version, 0), 120, "frames refined by v1")
    fleet.store.set_alias("bot-rb", "champion", v2.version, reason="promoted by hand")
    until(lambda: running(v2.version, 0), 120, "frames refined by v2")
    n = det.count()
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "fleet", "registry", "rollback", "bot-rb", "--reason", "fault test",
                    "--db", fleet.registry_url, "--artifacts", fleet.artifact_root], check=True, capture_output=True)
    t1 = time.monotonic()
    # the target is 5 s; the bound is generous (no wall-clock asserts), the figures are printed
    until(lambda: any(d.adapter_version == v1.version for d in det.since(n)), 60, "a frame refined by v1 after the rollback")
    print(f"rollback -> first frame refined by v1: {time.monotonic() - t0:.2f}s from the CLI's start, "
          f"{time.monotonic() - t1:.2f}s from its exit")
    until(lambda: running(v1.version, n), 60, "frames refined by v1 after the rollback")
    assert f"adapter v{v1.version} fetched and verified" in fleet.log(agent)
    fleet.kill(agent)
    m = det.count()
    again = fleet.start_agent("bot-rb-2", robot="bot-rb", fps=8.0)
    until(lambda: running(v1.version, m), 120, "frames refined by v1 after the restart")
    assert not any(d.adapter_version == v2.version for d in det.since(m))
    assert f"loaded cached adapter v{v1.version} (champion)" in fleet.log(again)
