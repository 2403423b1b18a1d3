"""How a benchmark ends: its figures for a machine (``--json``: one JSON document on stdout) or a
summary for a reader, never both mixed on stdout, so ``bench_x.py --json | jq`` always parses."""
from __future__ import annotations

import json

__all__ = ["print_figures"]


def print_figures(figures: dict, summary: str, as_json: bool) -> int:
    """Print ``figures`` as JSON when ``as_json``, else ``summary``; returns 0, the exit status."""
    print(json.dumps(figures, indent=1) if as_json else summary)
    return 0
