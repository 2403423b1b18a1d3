"""Strings a robot chooses (its environment, a manifest's meta, names and notes): checked where they
enter the fleet, escaped where they are shown to people.

- ``check_text`` / ``check_meta``: at the border (the orchestrator's onboarding): printable
  characters only (``str.isprintable``: no control character, no ANSI escape, no newline, no
  line or paragraph separator) and a bounded length, else ``TextError`` (code ``bad_text``).
- ``printable``: in every CLI output line that may hold such a string (``fleet registry show``,
  ``fleet registry robots list``...): each character that is not printable becomes a visible
  escape (``\\x1b``, ``\\n``), so a value stored before the border checked it, or written to the
  registry by hand, cannot move the cursor, recolour or forge lines on an operator's terminal.
"""
from __future__ import annotations

from typing import Any

__all__ = ["MAX_TEXT_CHARS", "MAX_META_ENTRIES", "TextError", "check_text", "check_meta", "printable"]

MAX_TEXT_CHARS = 200
MAX_META_ENTRIES = 64


class TextError(ValueError):
    """A robot-chosen string refused; ``code`` is ``bad_text``."""

    code = "bad_text"


def printable(text: Any) -> str:
    """``text`` (``str()`` of anything) with every non-printable character escaped."""
    text = str(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else _escape(c) for c in text)


def _escape(c: str) -> str:
    named = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}
    if c in named:
        return named[c]
    n = ord(c)
    return f"\\x{n:02x}" if n < 0x100 else f"\\u{n:04x}" if n < 0x10000 else f"\\U{n:08x}"


def check_text(value: Any, what: str, max_chars: int = MAX_TEXT_CHARS) -> str:
    """``value`` if it is a string of at most ``max_chars`` printable characters; TextError
    otherwise (the message shows the value escaped and cut short, never raw)."""
    if not isinstance(value, str):
        raise TextError(f"{what} must be a string, got {type(value).__name__}")
    if len(value) > max_chars:
        raise TextError(f"{what} has {len(value)} characters; at most {max_chars} are allowed")
    if not value.isprintable():
        shown = printable(value)
        raise TextError(f"{what} holds a control character or line break: {shown[:80]}{'...' if len(shown) > 80 else ''}")
    return value


def check_meta(meta: Any, what: str = "meta") -> dict:
    """A flat object of at most MAX_META_ENTRIES keys, each key a checked text and each value a
    checked text, a number, a boolean or null -> ``meta``; TextError otherwise."""
    if not isinstance(meta, dict):
        raise TextError(f"{what} must be an object, got {type(meta).__name__}")
    if len(meta) > MAX_META_ENTRIES:
        raise TextError(f"{what} has {len(meta)} entries; at most {MAX_META_ENTRIES} are allowed")
    for key, value in meta.items():
        check_text(key, f"{what} key", 64)
        if isinstance(value, str):
            check_text(value, f"{what}[{key!r}]")
        elif value is not None and not isinstance(value, (bool, int, float)):
            raise TextError(f"{what}[{key!r}] must be a string, a number, a boolean or null, got {type(value).__name__}")
    return meta
