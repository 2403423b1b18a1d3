"""The flags every service command shares, and what they set up for the process.

`fleet router`, `fleet tasknet serve` (and `python -m cloud_tasknet`), `fleet orchestrator`,
`fleet worker` and `fleet agent` take:

- ``--log-format text|json``: how events go to stderr (perception_common/runtime/logs.py);
  default ``$FLEET_LOG_FORMAT`` or text;
- ``-v/--verbose``: DEBUG events too (the default level is INFO: a service's status lines,
  such as "ready" and "stopping", are INFO events);
- ``--metrics-port PORT`` / ``--metrics-host HOST``: serve Prometheus metrics on
  ``http://HOST:PORT/metrics`` (perception_common/runtime/metrics.py); port 0, the default,
  serves none; the host defaults to 127.0.0.1.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
from collections.abc import Iterator

from perception_common.runtime.logs import FORMATS, configure_logging
from perception_common.runtime.metrics import serve_metrics

__all__ = ["LOG_FORMAT_ENV", "DEFAULT_METRICS_HOST", "add_service_flags", "configure_service_logging",
           "service_runtime"]

LOG_FORMAT_ENV = "FLEET_LOG_FORMAT"
DEFAULT_METRICS_HOST = "127.0.0.1"


def add_service_flags(parser: argparse.ArgumentParser) -> None:
    default_format = os.environ.get(LOG_FORMAT_ENV, "text")
    parser.add_argument("--log-format", choices=FORMATS, default=default_format if default_format in FORMATS else "text",
                        help=f"events on stderr as text or one JSON object per line (default ${LOG_FORMAT_ENV} or text)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log DEBUG events too (default: INFO and above)")
    parser.add_argument("--metrics-port", type=int, default=0,
                        help="serve Prometheus metrics on this port (default 0: no endpoint)")
    parser.add_argument("--metrics-host", default=DEFAULT_METRICS_HOST,
                        help=f"address the metrics endpoint binds to (default {DEFAULT_METRICS_HOST})")


def configure_service_logging(args: argparse.Namespace, service: str, instance: str | None = None) -> None:
    configure_logging(args.log_format, logging.DEBUG if args.verbose else logging.INFO, service, instance)


@contextlib.contextmanager
def service_runtime(args: argparse.Namespace, service: str, instance: str | None = None) -> Iterator[object | None]:
    """Logging as the flags say, and the metrics endpoint while the block runs (-> it, or None)."""
    configure_service_logging(args, service, instance)
    endpoint = serve_metrics(args.metrics_port, args.metrics_host)
    if endpoint is not None:
        logging.getLogger("perception_common.runtime.metrics").info(
            "metrics on %s", endpoint.url, extra={"event": "metrics_endpoint", "url": endpoint.url})
    try:
        yield endpoint
    finally:
        if endpoint is not None:
            endpoint.close()
