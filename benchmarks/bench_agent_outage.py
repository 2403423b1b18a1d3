"""The robot agent's frame rate with a TaskNet responder and during a responder outage, in one
run (target: the outage keeps at least 90 % of the normal rate; every outage frame is
published, marked "no TaskNet").

A router and a TaskNet responder (trained weights when present) run as real processes
(fleet.services.supervisor) on loopback; the agent runs here on a simulated camera paced at
``--fps``. Phase 1 measures ``--frames`` frames with the responder; then the responder is
SIGKILLed and phase 2 measures as many frames during the outage.

    .venv/bin/python benchmarks/bench_agent_outage.py [--fps 4] [--frames 20]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _zenoh_procs import weights_spec

from fleet.services.supervisor import Supervisor
from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from perception_common.transport import keys, wire
from perception_common.transport.zenoh_config import free_loopback_port, open_client
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.sources import SampleStream


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fps", type=float, default=4.0, help="camera pace (0: as fast as processed)")
    p.add_argument("--frames", type=int, default=20, help="frames measured per phase")
    p.add_argument("--environment", default="e1_dark_corridor")
    p.add_argument("--discovery-wait-s", type=float, default=0.0,
                   help="AgentConfig.tasknet_discovery_wait_s (2.0 reproduces the earlier per-frame wait)")
    args = p.parse_args()


    weights, described = weights_spec()
    env = load_environment(args.environment)
    router = f"tcp/127.0.0.1:{free_loopback_port()}"
    fps = args.fps or None
    out = Path(tempfile.mkdtemp(prefix="bench_outage_"))
    marks: dict[str, int] = {"with": 0, "without": 0}
    phase = ["with"]

    def on_det(sample) -> None:
        d = wire.decode(sample.payload.to_bytes(), wire.Detections)
        if d.tasknet_error is not None:
            marks[phase[0]] += 1

    with Supervisor(out / "logs") as sup:
        r = sup.start("router", ["router", "--listen", router])
        sup.wait_for_line(r, "listening", 30)
        tn = sup.start("tasknet", ["--router", router, "--weights", weights, "--responder-id", "tn-bench",
                                   "--workers", "1", "--torch-threads", "1"], module="cloud_tasknet")
        sup.wait_for_line(tn, "serving", 120)
        with open_client(router) as session:
            sub = session.declare_subscriber(keys.detections("bench-bot"), on_det)
            cfg = AgentConfig(robot_id="bench-bot", router=router, environment=args.environment, k=30,
                              cache_dir=str(out / "cache"), health_interval_s=1.0,
                              tasknet_discovery_wait_s=args.discovery_wait_s)

            def frames(start: int) -> SampleStream:
                return SampleStream(lambda seed: render_frame(env, seed), limit=args.frames, start=start, fps=fps)

            agent = Agent(cfg, session, frames(0)).start()
            try:
                agent.run()  # warm-up: first frames, model caches
                rates = {}
                for name, start in (("with", 1000), ("without", 2000)):
                    if name == "without":
                        tn.proc.kill()  # SIGKILL: an outage, not a clean stop
                        tn.proc.wait(10)
                    phase[0] = name
                    agent.frame_loop.source = frames(start)
                    before = agent.report.frames
                    agent.run()
                    rates[name] = (agent.report.frames - before) / agent.frame_loop.run_s
                time.sleep(0.5)  # the last detections in flight
            finally:
                agent.stop()
                sub.undeclare()
    ratio = rates["without"] / rates["with"]
    pace = f"camera paced at {args.fps:g} fps" if fps else "unpaced camera"
    print(f"agent frame rate ({pace}, {args.frames} frames per phase, per-frame discovery wait "
          f"{args.discovery_wait_s:g} s, TaskNet {described}):")
    print(f"  with the responder:        {rates['with']:6.2f} fps, {marks['with']} frame(s) marked no-TaskNet")
    print(f"  responder SIGKILLed:       {rates['without']:6.2f} fps, {marks['without']} of {args.frames} frame(s) "
          f"marked no-TaskNet")
    print(f"  outage / normal rate:      {ratio * 100:6.1f} % (target >= 90 %)")
    return 0 if ratio >= 0.9 and marks["without"] >= args.frames - 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
