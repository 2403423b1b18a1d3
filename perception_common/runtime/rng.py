"""Torch's global RNG kept to one call: ``restores_torch_rng``.

A training function seeds torch's global generator so that module initialisation and dropout
are reproducible; run under this decorator, that seed holds only during the call and the
process's generator is restored afterwards, so a library function never changes process-wide
state (seeding the process stays the entry points' job)."""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

__all__ = ["F", "restores_torch_rng"]

F = TypeVar("F", bound=Callable)


def restores_torch_rng(fn: F) -> F:
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import torch  # lazy: perception_common does not need torch to import

        with torch.random.fork_rng(devices=[]):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
