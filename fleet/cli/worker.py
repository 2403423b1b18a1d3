"""`fleet worker`: claim adaptation jobs from the registry, adapt, gate, announce
(fleet/services/worker.py). Run as many as wanted, on any machine sharing the registry URL.
Every WorkerConfig field is a flag."""
from __future__ import annotations

import argparse

from fleet.cli.config_flags import register_service

__all__ = ["register"]


def register(parser: argparse.ArgumentParser) -> None:
    from fleet.services.worker import WorkerConfig, run

    register_service(parser, WorkerConfig, run, "worker")
