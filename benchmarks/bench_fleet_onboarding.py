"""Onboarding-to-champion wall time for one robot, and the agent's memory (RSS).

Runs `fleet demo --robots 1 --json` (router, TaskNet responder, orchestrator, one worker, one
robot agent: real processes on loopback) and prints, from the robot's own timeline: upload
time, adaptation time, onboarding start -> champion swapped in, adapter fetch time, agent RSS
and the frame time with the adapter.

    .venv/bin/python benchmarks/bench_fleet_onboarding.py [--json] [--onboard-samples 60] [demo flags...]
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from _figures import print_figures

from perception_common.runtime import child_processes

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    extra = sys.argv[1:]
    as_json = "--json" in extra  # this script's own flag; the demo always reports JSON to it
    extra = [a for a in extra if a != "--json"]
    if "--onboard-samples" not in extra:
        extra += ["--onboard-samples", "60"]
    cmd = [sys.executable, "-m", "fleet", "demo", "--robots", "1", "--eval-frames", "20", "--no-report",
           "--out-dir", "fleet-data/bench_onboarding", "--json", *extra]
    t = time.monotonic()
    p = child_processes.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.monotonic() - t
    if p.returncode != 0:
        print(p.stderr[-4000:])
        return 1
    res = json.loads(p.stdout)
    r = res["robots"][0]
    tm = r["timings"]
    figures = {"demo_wall_s": res["wall_s"], "process_wall_s": round(wall, 1), **tm,
               "agent_rss_mb": r["agent_rss_mb"], "adapter_version": r["adapter_version"], "gate": r["gate"]}
    return print_figures(figures, f"one robot ({r['environment']}): onboarding -> champion {tm['onboarding_to_champion_s']} s "
                         f"(upload {tm['upload_s']} s, adaptation {tm['adaptation_s']} s, fetch {tm['adapter_fetch_s']} s); "
                         f"agent RSS {r['agent_rss_mb']} MB; {tm['frame_ms_median']} ms/frame; whole demo {res['wall_s']} s",
                         as_json)


if __name__ == "__main__":
    raise SystemExit(main())
