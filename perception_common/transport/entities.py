"""Undeclaring what a session declared (publishers, subscribers, queryables, liveliness tokens)
on the way out."""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

__all__ = ["undeclare_all"]


def undeclare_all(entities: Iterable[Any]) -> None:
    """Undeclare each of ``entities`` (None entries skipped). One that fails, because its
    session is already closed, is already gone: a stopping service goes on with the rest."""
    for entity in entities:
        if entity is None:
            continue
        try:
            entity.undeclare()
        except Exception:  # closed with its session
            pass
