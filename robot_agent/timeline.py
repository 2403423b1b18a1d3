"""The agent's timeline: start, cached adapter, champion announced, adapter ready / installed,
onboarded, evaluating... each with its time in seconds since the agent was built. The summary
carries it (robot_agent/agent_report.py) and the demo reads its timings from it
(fleet/demo/run.py)."""
from __future__ import annotations

import time
from typing import Any


class Timeline:
    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.events: list[dict] = []

    def record(self, name: str, **extra: Any) -> None:
        self.events.append({"event": name, "t": round(time.monotonic() - self.t0, 3), **extra})
