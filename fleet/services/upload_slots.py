"""Who may open an upload, and for how long: the orchestrator's upload slots, per identity.

A robot holds at most ``per_robot`` uploads in progress (default 2) and at most
``robot_quota_bytes`` of disk: what it has stored (its committed uploads, kept in the artifact
store for its jobs and datasets: ``stored``, which the orchestrator counts with
fleet/services/robot_storage.py) and the manifests' sizes of its open uploads; every upload
ends ``max_duration_s`` after it began, however often chunks arrive (a chunk only proves the
robot is alive; it does not buy more time), or ``idle_timeout_s`` after its last chunk. Since
``max_open`` (all robots together) is larger than ``per_robot`` (the orchestrator's config
requires it), one robot cannot take every slot: the others can always begin.

Times come from ``clock`` (``time.monotonic`` in service; a test passes its own).
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["SlotPolicy", "Refusal", "UploadSlots"]


@dataclass(frozen=True)
class SlotPolicy:
    max_open: int = 16
    per_robot: int = 2
    idle_timeout_s: float = 300.0
    max_duration_s: float = 1800.0
    robot_quota_bytes: int = 1024 * 2**20

    def __post_init__(self) -> None:
        if not 1 <= self.per_robot <= self.max_open:
            raise ValueError(f"upload slots: per_robot ({self.per_robot}) must be within [1, max_open ({self.max_open})]")
        if min(self.idle_timeout_s, self.max_duration_s) <= 0 or self.robot_quota_bytes < 1:
            raise ValueError("upload slots: timeouts and the quota must be > 0")


@dataclass(frozen=True)
class Refusal:
    code: str  # an UploadError code: "busy" or "over_quota"
    message: str


@dataclass
class _Slot:
    robot: str
    size: int
    began: float
    touched: float


class UploadSlots:
    def __init__(self, policy: SlotPolicy = SlotPolicy(), clock: Callable[[], float] = time.monotonic):
        self.policy = policy
        self.clock = clock
        self._slots: dict[str, _Slot] = {}
        self._lock = threading.Lock()

    def admit(self, robot: str, upload_id: str, size: int, stored: int = 0) -> Refusal | None:
        """Take a slot for ``upload_id`` of ``size`` bytes, its robot storing ``stored`` bytes
        already -> None, or the Refusal (nothing taken)."""
        p = self.policy
        with self._lock:
            mine = [s for s in self._slots.values() if s.robot == robot]
            if len(mine) >= p.per_robot:
                return Refusal("busy", f"robot {robot!r} already has {len(mine)} upload(s) in progress (at most "
                                       f"{p.per_robot}); finish or abort one first")
            held = sum(s.size for s in mine)
            if stored + held + size > p.robot_quota_bytes:
                return Refusal("over_quota", f"robot {robot!r} would hold {(stored + held + size) / 2**20:.2f} MiB: "
                                             f"{stored / 2**20:.2f} MiB of stored uploads, {(held + size) / 2**20:.2f} MiB "
                                             f"in progress; its quota is {p.robot_quota_bytes / 2**20:.2f} MiB")
            if len(self._slots) >= p.max_open:
                return Refusal("busy", f"{len(self._slots)} uploads already in progress; try again later")
            now = self.clock()
            self._slots[upload_id] = _Slot(robot, int(size), now, now)
        return None

    def touch(self, upload_id: str) -> bool:
        """A chunk arrived: False if the upload is past its idle timeout or its maximum duration
        (then it must be dropped), else True (its idle timer restarts; its end does not move)."""
        now = self.clock()
        with self._lock:
            slot = self._slots.get(upload_id)
            if slot is None or self._over(slot, now):
                return False
            slot.touched = now
            return True

    def _over(self, slot: _Slot, now: float) -> bool:
        return now - slot.touched > self.policy.idle_timeout_s or now - slot.began > self.policy.max_duration_s

    def expired(self) -> list[str]:
        """The uploads past their idle timeout or maximum duration (still held: ``release`` them)."""
        now = self.clock()
        with self._lock:
            return [u for u, s in self._slots.items() if self._over(s, now)]

    def release(self, upload_id: str) -> None:
        with self._lock:
            self._slots.pop(upload_id, None)

    def held_by(self, robot: str) -> int:
        with self._lock:
            return sum(s.robot == robot for s in self._slots.values())
