"""Service logs: every event on stderr, as text for a person or as one JSON object per line.

stdout is left to command output (a summary, ``--json`` results); status and events of the
services (router, TaskNet responder, orchestrator, workers, agents) are log records.

A JSON line holds ``ts`` (UTC, ISO 8601 with milliseconds), ``level``, ``logger``,
``message``, ``service`` and ``instance`` (when the service set them) and every ``extra``
field of the record, e.g. ``log.info("job done", extra={"event": "job_done", "job_id": 7})``
gives ``{..., "message": "job done", "event": "job_done", "job_id": 7}``. An exception's
traceback goes in ``exc``. Values JSON cannot hold are written as their ``str``.
"""
from __future__ import annotations

import json
import logging
import sys
from datetime import UTC, datetime
from typing import TextIO

__all__ = ["FORMATS", "TEXT_FORMAT", "JsonFormatter", "configure_logging"]

FORMATS = ("text", "json")
TEXT_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
# Attributes every LogRecord has; anything else on a record came in through ``extra``.
_RECORD_FIELDS = frozenset(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime", "taskName"}
# Libraries whose INFO lines are noise in a service log (alembic announces its SQL dialect).
_QUIET = ("alembic",)


class JsonFormatter(logging.Formatter):
    """One JSON object per record, on one line."""

    def __init__(self, service: str | None = None, instance: str | None = None) -> None:
        super().__init__()
        self.service, self.instance = service, instance

    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        if self.service:
            doc["service"] = self.service
        if self.instance:
            doc["instance"] = self.instance
        for key, value in vars(record).items():
            if key not in _RECORD_FIELDS and not key.startswith("_") and key not in doc:
                doc[key] = value
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str, ensure_ascii=False)


def configure_logging(fmt: str = "text", level: int = logging.INFO, service: str | None = None,
                      instance: str | None = None, stream: TextIO | None = None) -> logging.Handler:
    """Send every record at ``level`` and above to ``stream`` (stderr) in ``fmt``; replaces the
    root logger's handlers (call it once, from a process entry point). Returns the handler."""
    if fmt not in FORMATS:
        raise ValueError(f"log format {fmt!r} not in {FORMATS}")
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter(service, instance) if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    for name in _QUIET:
        logging.getLogger(name).setLevel(max(level, logging.WARNING))
    return handler
