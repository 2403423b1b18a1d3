"""Multi-host test over Linux network namespaces (tests/netns/mesh.py builds and removes them):
a cloud (router, TaskNet responder, orchestrator, PostgreSQL), two buildings (a router meshed
to the cloud's over mutual TLS, two robots each) and a workers host (two workers reaching the
registry over the network; no folder is shared). All four robots onboard end to end; then one
building's link goes down for 30 s, with a CPU-bound process running beside the fleet: its robots
keep their frame loop at 90 % of their frame rate or more (each TaskNet query ends at the frame's
deadline, not at the TaskNet timeout), each frame marked no-TaskNet; a champion is promoted for
one of them meanwhile; after the link is back they get
detections again and catch up with that champion. Nothing is lost in the cloud.

Marked ``netns`` (excluded from the default suite): ``make netns``. Skipped, with the reason,
where namespaces cannot be made (not root, no iproute2) or PostgreSQL is not installed. Every
wait is bounded; measured times (e.g. detections' return after the link) are printed and
recorded, not asserted, except the frame rate during the outage that this test is about.
"""
from __future__ import annotations

import json
import os
import sys
import time

import pytest
from mesh import Mesh, unavailable, wait

pytestmark = [pytest.mark.netns, pytest.mark.timeout(900)]

ROBOTS = {"b1": ["r1", "r2"], "b2": ["r3", "r4"]}
OUTAGE_S = 30.0
FPS = 2.0
# a CPU-bound process beside the fleet for the outage (and a little longer), then it ends by itself
CPU_HOG = "import sys, time\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end:\n    pass\n"


@pytest.fixture
def mesh(tmp_path):
    why = unavailable()
    if why:
        pytest.skip(f"netns test skipped: {why}")
    m = Mesh(tmp_path)
    try:
        m.build_network()
        yield m
    finally:
        m.close()
        assert not any(ns in os.popen("ip netns list").read() for ns in m.ns.values())


def _dets(mesh, b, robot, since=0.0):
    return [r for r in mesh.rows(b, "det") if r["robot_id"] == robot and r["t"] >= since]


def test_four_robots_two_buildings_survive_a_30s_link_outage(mesh):
    t0 = time.monotonic()
    # the links are the only routes: no default route anywhere, only 198.18.0.0/15
    for name in mesh.ns:
        routes = mesh.routes(name)
        assert "default" not in routes and all(line.startswith("198.18.") for line in routes.splitlines()), routes
    mesh.issue_credentials(ROBOTS)
    mesh.start_postgres()
    mesh.start_cloud()
    for w in ("w1", "w2"):
        mesh.start_worker(w)
    for b in ROBOTS:
        mesh.start_building(b)
    robots = {}
    for i, (b, names) in enumerate(ROBOTS.items()):
        for j, r in enumerate(names):
            robots[r] = (b, mesh.start_robot(b, r, seed=10 * i + j, fps=FPS))
    figures = {"setup_s": round(time.monotonic() - t0, 1)}

    # 1. all four onboard end to end: job succeeded, champion announced, frames on the adapter
    def adapted(r):
        b = robots[r][0]
        return any(d["mode"] == "adapted" and d["adapter_version"] for d in _dets(mesh, b, r))

    wait(lambda: all(adapted(r) for r in robots), 600, "all four robots detecting with their adapters")
    figures["onboarded_all_s"] = round(time.monotonic() - t0, 1)
    jobs = {(j["robot_id"], j["job_id"]): j for j in mesh.rows("b2", "job") if j["state"] in ("succeeded", "failed")}
    assert {r for r, _ in jobs} == set(robots) and all(j["state"] == "succeeded" for j in jobs.values()), jobs
    v_before = max(d["adapter_version"] for d in _dets(mesh, "b1", "r1") if d["adapter_version"])

    # 2. building b1's link goes down for 30 s; a new champion for r1 is made meanwhile
    hog = mesh.sup.start_command("cpu-hog", [sys.executable, "-c", CPU_HOG, str(OUTAGE_S + 10)])
    t_down = time.time()
    mesh.set_link("b1", up=False)
    job_id = int(mesh.cloud_ops("requeue", mesh.pg_url("127.0.0.1"), "r1"))
    wait(lambda: any(c["robot_id"] == "r1" and c["version"] > v_before for c in mesh.rows("b2", "champion")), OUTAGE_S - 2,
         "r1's new champion announced in the cloud during the outage")
    time.sleep(max(0.0, t_down + OUTAGE_S - time.time()))
    t_up = time.time()
    mesh.set_link("b1", up=True)
    figures["champion_promoted_during_outage"] = True

    # during the outage: frames kept coming, each one marked no-TaskNet once the link was gone
    for r in ROBOTS["b1"]:
        during = [d for d in _dets(mesh, "b1", r, t_down) if d["t"] < t_up]
        marked = [d for d in during if d["mode"] == "none" and d["tasknet_error"]]
        figures[f"{r}_outage_frames"] = len(during)
        figures[f"{r}_outage_frames_marked"] = len(marked)
        first_marked = min(d["t"] for d in marked) - t_down
        figures[f"{r}_first_marked_after_s"] = round(first_marked, 2)
        assert len(marked) >= 10, (r, len(during), len(marked))
        # the frame rate held: no frame waited out a TaskNet timeout
        assert len(during) >= 0.9 * FPS * OUTAGE_S, (r, len(during), sorted({d["tasknet_error"] for d in marked}))
        # after the first marked frame every frame of the outage is marked (none answered)
        assert all(d["mode"] == "none" for d in during if d["t"] >= t_down + first_marked), r
    # b2 was not affected
    assert any(d["tasknet_error"] is None for r in ROBOTS["b2"] for d in _dets(mesh, "b2", r, t_down + 5) if d["t"] < t_up)

    # 3. after it: detections again, and r1 on the champion promoted meanwhile
    def resumed(r):
        ok = [d for d in _dets(mesh, "b1", r, t_up) if d["tasknet_error"] is None]
        return ok and min(d["t"] for d in ok) - t_up

    for r in ROBOTS["b1"]:
        figures[f"{r}_detections_back_after_s"] = round(wait(lambda r=r: resumed(r), 120, f"{r}'s detections after the link"), 2)
    def caught_up():
        new = [d for d in _dets(mesh, "b1", "r1", t_up) if (d["adapter_version"] or 0) > v_before and d["mode"] == "adapted"]
        return new and min(d["t"] for d in new) - t_up
    figures["r1_new_champion_after_s"] = round(wait(caught_up, 120, "r1 on the champion promoted during the outage"), 2)

    # nothing lost: every robot process alive, every job of the cloud done once
    assert not mesh.sup.dead(set(robots)), [c.name for c in mesh.sup.dead()]
    final = {}
    for j in mesh.rows("b2", "job"):
        final[j["job_id"]] = j
    assert final[job_id]["state"] == "succeeded" and all(j["state"] != "failed" for j in final.values())
    mesh.sup.stop(hog)  # it ends by itself; it is no fleet process
    dead = [c for c in mesh.sup.dead() if c is not hog]
    assert not dead, [(c.name, c.tail()) for c in dead]
    figures["total_s"] = round(time.monotonic() - t0, 1)
    print("netns figures:", json.dumps(figures))
    report = os.environ.get("FLEET_NETNS_REPORT")
    if report:
        with open(report, "w") as f:
            json.dump(figures, f, indent=1)
