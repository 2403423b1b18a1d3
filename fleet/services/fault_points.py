"""Named points where a fleet process can be held for a fault-injection test to SIGKILL it.

A process started with ``FLEET_FAULT_PAUSE=<point>[,<point>...]`` prints
``fault point <point> reached`` when it gets to one of those points and then sleeps there (up
to ``HOLD_S``), so a test (tests/faults/) can kill it in exactly that window: e.g. a worker
after it claimed a job and before it registered a version. Unset (always, outside those
tests) ``reached`` only reads the environment and returns.

Points: ``worker.claimed`` (job claimed, nothing registered), ``worker.registered`` (version
registered, job not completed).
"""
from __future__ import annotations

import os
import time

__all__ = ["ENV", "HOLD_S", "reached"]

ENV = "FLEET_FAULT_PAUSE"
HOLD_S = 300.0  # long enough for any test to kill the process; bounded so nothing hangs for ever


def reached(point: str) -> None:
    """Hold here if ``FLEET_FAULT_PAUSE`` names ``point``."""
    wanted = os.environ.get(ENV, "")
    if wanted and point in wanted.split(","):
        print(f"fault point {point} reached (pid {os.getpid()})", flush=True)
        time.sleep(HOLD_S)
