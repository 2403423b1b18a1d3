"""`fleet orchestrator`: accept onboarding uploads, queue adaptation jobs, publish job status,
serve adapters (fleet/services/orchestrator.py). Every OrchestratorConfig field is a flag."""
from __future__ import annotations

import argparse

from fleet.cli.config_flags import register_service

__all__ = ["register"]


def register(parser: argparse.ArgumentParser) -> None:
    from fleet.services.orchestrator import OrchestratorConfig, run

    register_service(parser, OrchestratorConfig, run, "orchestrator")
