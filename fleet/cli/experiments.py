"""`fleet experiments run|yardstick|selection|anchored-prior|image-branch-prior`.

- ``run``: the R2SNet paper's Table I, Fig. 4 and head ablation on simulated target environments
  (fleet/experiments/paper.py). Markdown tables, PNG plots and results.json land in ``--out``.
- ``yardstick``: every method against the recalibrated TaskNet over the full curve, with
  bootstrap intervals, operating points and ceilings (fleet/experiments/yardstick.py);
  yardstick.json and yardstick.md land in ``--out``.
- ``selection``: a 100-frame pool plus 60 frames chosen by uncertainty against plus 120 random
  ones, on TP@BFD and full-curve mAP with paired intervals, over the targets and 3 seeds
  (fleet/experiments/selection.py); selection.json lands in ``--out``.
- ``anchored-prior``: pre-trains the anchored head on many domain-randomised buildings and
  scores it on held-out ones against the untrained head (fleet/experiments/anchored_prior.py).
- ``image-branch-prior``: pre-trains the anchored adapter's image branch on many
  domain-randomised buildings and writes its weights, the adapter's starting point
  (fleet/experiments/image_branch_prior.py).

``--json`` prints the figures as one JSON document on stdout (progress goes to stderr)."""
from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path

from fleet.cli.config_flags import config_or_usage_error
from perception_common.config import add_config_flags
from perception_common.runtime.malloc import tune_malloc

__all__ = ["register"]


def register(parser: argparse.ArgumentParser) -> None:
    from fleet.experiments.paper import ExperimentConfig

    verbs = parser.add_subparsers(dest="verb", metavar="VERB")
    p = _verb(verbs, "run", "run the experiments, write tables and plots", ExperimentConfig, _run)
    p.add_argument("--quick", action="store_true", help="fewer frames, epochs and settings (same structure)")

    from fleet.experiments.yardstick import YardstickConfig

    p = _verb(verbs, "yardstick", "every method vs the recalibrated TaskNet over the full curve, with intervals",
              YardstickConfig, _yardstick)
    p.add_argument("--combine", nargs="+", default=None, metavar="RUN_DIR",
                   help="run nothing: combine finished runs on the same frames (later ones override a method) into --out")

    from fleet.experiments.selection import SelectionExperimentConfig

    p = _verb(verbs, "selection", "frames chosen by uncertainty vs twice as many random ones, added to a small pool",
              SelectionExperimentConfig, _selection)
    p.add_argument("--quick", action="store_true", help="one environment and seed, small pool and test set (same structure)")
    p.add_argument("--stored-only", action="store_true",
                   help="run nothing: summarise the (environment, seed) runs already stored in --out with these settings")

    # lazy: loads torch (only `fleet experiments` registers this)
    from fleet.experiments.anchored_prior import AnchoredPriorConfig

    p = _verb(verbs, "anchored-prior", "pre-train the anchored head on randomised buildings, score it on held-out ones",
              AnchoredPriorConfig, _anchored_prior)
    p.add_argument("--out", default=None, help="also write the JSON document to this file")

    from fleet.experiments.image_branch_prior import ImageBranchPriorConfig

    _verb(verbs, "image-branch-prior", "pre-train the image branch on randomised buildings, write its weights",
          ImageBranchPriorConfig, _image_branch_prior)


def _verb(verbs, name: str, help_text: str, config: type, func: Callable[[argparse.Namespace], int]) -> argparse.ArgumentParser:
    """The verb ``name``: a flag per ``config`` field, ``--json``, and ``func`` to run it."""
    p = verbs.add_parser(name, help=help_text)
    add_config_flags(p, config)
    p.add_argument("--json", action="store_true", help="print the results as one JSON document on stdout")
    p.set_defaults(func=func)
    return p


def _run(args: argparse.Namespace) -> int:
    from fleet.experiments.paper import ExperimentConfig, quick_config, run_experiments, stderr_log

    cfg = config_or_usage_error(ExperimentConfig, args)
    if args.quick:
        cfg = quick_config(cfg)
    log = stderr_log if args.json else print
    import torch

    tune_malloc()
    torch.set_num_threads(cfg.threads)
    try:
        doc = run_experiments(cfg, log)
    except (FileNotFoundError, ValueError) as e:  # missing weights, unknown or bad environment files
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(doc, indent=2, default=str))
    return 0


def _yardstick(args: argparse.Namespace) -> int:
    from fleet.experiments.yardstick import YardstickConfig, markdown, run_yardstick

    cfg = config_or_usage_error(YardstickConfig, args)
    if args.combine:
        from fleet.experiments.yardstick import combine_runs

        doc = combine_runs(args.combine, cfg.out)
        print(json.dumps(doc, indent=2, default=str) if args.json else markdown(doc))
        return 0
    doc = _run_on_one_thread(run_yardstick, cfg, args.json, markdown, "yardstick.md")
    if doc is None:
        return 2
    if args.json:
        print(json.dumps(doc, indent=2, default=str))
    return 0


def _run_on_one_thread(run, cfg, as_json: bool, markdown=None, md_name: str = "") -> dict | None:
    """``run(cfg, log)`` on one torch thread, its markdown (when given) written to
    ``cfg.out``/``md_name``; None (the error printed) for missing weights and unknown or bad
    environment files."""
    import torch

    from fleet.experiments.paper import stderr_log

    torch.set_num_threads(1)  # the figures do not depend on it; 1 thread keeps a shared machine usable
    try:
        doc = run(cfg, stderr_log if as_json else print)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return None
    if markdown is not None:
        (Path(cfg.out) / md_name).write_text(markdown(doc) + "\n")
    return doc


def _selection(args: argparse.Namespace) -> int:
    from fleet.experiments.selection import (
        SelectionExperimentConfig,
        markdown,
        quick_selection_config,
        run_selection_experiment,
    )

    cfg = config_or_usage_error(SelectionExperimentConfig, args)
    if args.quick:
        cfg = quick_selection_config(cfg)
    run = functools.partial(run_selection_experiment, stored_only=args.stored_only)
    doc = _run_on_one_thread(run, cfg, args.json, markdown, "selection.md")
    if doc is None:
        return 2
    print(json.dumps(doc, indent=2, default=str) if args.json else markdown(doc))
    return 0


def _anchored_prior(args: argparse.Namespace) -> int:
    from fleet.experiments.anchored_prior import AnchoredPriorConfig, run_anchored_prior

    doc = _run_on_one_thread(run_anchored_prior, config_or_usage_error(AnchoredPriorConfig, args), args.json)
    if doc is None:
        return 2
    text = json.dumps(doc, indent=2, default=str)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    if args.json:
        print(text)
    return 0


def _image_branch_prior(args: argparse.Namespace) -> int:
    from fleet.experiments.image_branch_prior import ImageBranchPriorConfig, run_image_branch_prior

    doc = _run_on_one_thread(run_image_branch_prior, config_or_usage_error(ImageBranchPriorConfig, args), args.json)
    if doc is None:
        return 2
    if args.json:
        print(json.dumps(doc, indent=2, default=str))
    return 0
