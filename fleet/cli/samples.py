"""`fleet samples select|export|import`: from a robot's recording to labelled samples it uploads
(fleet/labelling/; the steps for a person: docs/labelling.md).

- ``select DIR``: choose the frames of the recording ``DIR`` (``fleet agent --record DIR``) most
  worth labelling; writes ``DIR/selection.json`` (the frames and every frame's scores);
- ``export DIR``: the selected frames with the robot's detections as pre-labels, for CVAT
  (``--format cvat``), Label Studio (``label-studio``) or any COCO tool (``coco``);
- ``import FILE``: the tool's corrected export -> a COCO folder (``--out``), ready for
  ``fleet agent --robot R --onboard OUT``.

Exit codes: 0 ok, 2 bad input (the message starts with the error's code, e.g. ``bad_cvat:``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleet.cli.config_flags import config_or_usage_error
from fleet.labelling.errors import LabellingError
from fleet.labelling.export import ExportConfig, export_task
from fleet.labelling.importing import ImportConfig, import_task
from fleet.labelling.selection import SELECTION_FILE, SelectionConfig, read_selection, select_recording
from perception_common.config import add_config_flags
from perception_common.recording import RecordingError, read_recording

__all__ = ["register"]


def register(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB")
    p = verbs.add_parser("select", help="choose the recorded frames most worth labelling")
    p.add_argument("recording", metavar="DIR", help="a robot's recording (fleet agent --record DIR)")
    add_config_flags(p, SelectionConfig)
    p.add_argument("--json", action="store_true", help="print the selection document")
    p.set_defaults(func=_select)

    p = verbs.add_parser("export", help="the selected frames with pre-labels, for CVAT / Label Studio / COCO")
    p.add_argument("recording", metavar="DIR", help="the recording the selection was made on")
    add_config_flags(p, ExportConfig)
    p.set_defaults(func=_export)

    p = verbs.add_parser("import", help="a labelling tool's corrected export -> a COCO folder to upload")
    p.add_argument("file", metavar="FILE", help="the tool's export: annotations.xml / CVAT zip, Label Studio JSON, COCO JSON")
    add_config_flags(p, ImportConfig)
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    p.set_defaults(func=_import)


def _bad(e: LabellingError) -> int:
    print(f"error: {e}", file=sys.stderr)
    return 2


def _select(args: argparse.Namespace) -> int:
    cfg = config_or_usage_error(SelectionConfig, args)
    try:
        doc = select_recording(args.recording, cfg)
    except LabellingError as e:
        return _bad(e)
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        where = cfg.out or str(Path(args.recording) / SELECTION_FILE)
        top = ", ".join(f"{r['image'].rsplit('/', 1)[-1]} ({r['score']:.2f})" for r in doc["selected"][:5])
        print(f"selected {doc['n']} of {doc['pool']} frames ({doc['strategy']}) -> {where}\n  first: {top}")
    return 0


def _export(args: argparse.Namespace) -> int:
    cfg = config_or_usage_error(ExportConfig, args)
    try:
        try:
            frames = read_recording(args.recording)
        except RecordingError as e:
            raise LabellingError("bad_recording", str(e)) from None
        chosen = read_selection(cfg.selection or Path(args.recording) / SELECTION_FILE, frames)
        path = export_task(chosen, cfg.format, cfg.out, cfg.image_prefix)
    except LabellingError as e:
        return _bad(e)
    print(f"exported {len(chosen)} frames with pre-labels ({cfg.format}): {path} (images in {Path(cfg.out) / 'images'})")
    return 0


def _import(args: argparse.Namespace) -> int:
    cfg = config_or_usage_error(ImportConfig, args)
    images = cfg.images or str(Path(args.file).parent / "images")
    try:
        counts = import_task(args.file, cfg.format, images, cfg.out, cfg.prelabels)
    except LabellingError as e:
        return _bad(e)
    if args.json:
        print(json.dumps(counts))
    else:
        print(f"imported {counts['samples']} labelled frames ({counts['boxes']} doors) -> {cfg.out} "
              f"(upload: fleet agent --robot ROBOT --onboard {cfg.out})")
    return 0
