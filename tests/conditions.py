"""Waiting on a condition in tests without wall-clock asserts: poll it up to a bound."""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def wait_for(cond: Callable[[], Any], timeout_s: float = 10.0, poll_s: float = 0.02) -> Any:
    """Poll ``cond`` until it returns something truthy or ``timeout_s`` passes -> its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(poll_s)
