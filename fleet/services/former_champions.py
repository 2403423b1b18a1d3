"""Which of a robot's former champions the gate re-judges (fleet/services/gate.py, "the
best-ever champion"): a bounded set, so a job's cost does not grow with the robot's history.

They are the ``n`` newest distinct versions the champion alias pointed to before the current
one (its history, adapter_registry/aliases.py), and the best-ever champion the current
champion's own gate recorded (``metrics.gate.figures.trusted.best_ever``). The trusted frames
and the set of champions change only when a version is promoted, so that record is the best
of every champion the robot had up to the current one, as judged then; re-judging it with the
window on the current trusted frames carries the best-ever forward however long the history.
A version no longer stored (gc) is left out.
"""
from __future__ import annotations

import logging
from typing import Any

from adapter_registry.errors import NotFound

__all__ = ["recorded_best_ever", "former_champions"]

log = logging.getLogger("fleet.services.former_champions")


def recorded_best_ever(version: Any) -> int | None:
    """The best-ever champion ``version``'s gate recorded (None: none recorded)."""
    gate = (getattr(version, "metrics", None) or {}).get("gate")
    best = (((gate or {}).get("figures") or {}).get("trusted") or {}).get("best_ever") if isinstance(gate, dict) else None
    v = best.get("version") if isinstance(best, dict) else None
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def former_champions(store: Any, robot_id: str, champion: Any, n: int) -> list:
    """The robot's former champions to re-judge (see the module docstring), newest first; never
    the current ``champion`` (None: the robot has none, and so no former one to judge against)."""
    if champion is None:
        return []
    wanted: list[int] = []
    for event in reversed(store.alias_history(robot_id, "champion")):
        if len(wanted) >= n:
            break
        v = event.to_version
        if v is not None and v != champion.version and v not in wanted:
            wanted.append(v)
    best = recorded_best_ever(champion)
    if best is not None and best != champion.version and best not in wanted:
        wanted.append(best)
    found = []
    for v in wanted:
        try:
            found.append(store.get_version(robot_id, v))
        except NotFound:
            log.info("former champion v%s of %s is no longer stored: judged without it", v, robot_id)
    return found
