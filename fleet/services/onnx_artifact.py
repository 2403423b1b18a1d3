"""A version's ONNX, exported by the worker and stored beside the version.

The robot runs adapters on onnxruntime (robot_agent/onnx_refiner.py) and never exports one
itself: the worker exports each version once (r2snet/export.py, which checks the graph against
torch), puts the file in the registry's artifact store and records ``{"sha256", "size",
"seconds"}`` under ``onnx`` in the version's config. The fleet signature covers that digest
(fleet/security/signatures.py), the orchestrator serves the file on keys.adapter_onnx(robot)
and the registry's gc keeps it as long as the version (adapter_registry/retention.py).
"""
from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

from r2snet.export import ExportTemplates, export_adapter

__all__ = ["export_onnx"]

log = logging.getLogger("fleet.services.worker")


def export_onnx(artifact: bytes, kind: str, artifacts: Any, templates: ExportTemplates | None = None) -> dict | None:
    """Export adapter ``artifact`` of ``kind`` and store it in ``artifacts`` (an ArtifactStore)
    -> the version config's ``onnx`` entry, or None for a kind without a network, or when the
    export fails (logged: the robots then refine on torch). ``templates``: the graphs this
    process exported before (a worker keeps one: its adapters differ only in their weights)."""
    if kind == "recalibrated_tasknet":
        return None
    t0 = time.monotonic()
    try:
        with tempfile.TemporaryDirectory(prefix="onnx-export-") as tmp:
            report = export_adapter(artifact, Path(tmp) / "adapter.onnx", templates=templates)
            data = Path(report.path).read_bytes()
        info = artifacts.put(data)
    except Exception as e:  # an adapter the exporter cannot reproduce within tolerance, a full disk
        log.warning("ONNX export failed (%s: %s): the version goes out without one", type(e).__name__, e)
        return None
    return {"sha256": info.sha256, "size": info.size, "seconds": round(time.monotonic() - t0, 2),
            "from_template": report.from_template}
