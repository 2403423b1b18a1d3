"""`fleet tasknet train|eval|serve`."""
from __future__ import annotations

import argparse

from fleet.pipelines import tasknet_train as tasknet_training

__all__ = ["register"]


def register(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB")
    # train / eval: fleet/pipelines/tasknet_train.py (built-in TaskNet on the simulated general domain)

    tasknet_training.register_train(verbs.add_parser("train", help="train the built-in TaskNet on the general domain"))
    tasknet_training.register_eval(verbs.add_parser("eval", help="mAP of a TaskNet on general and target environments"))
    # serve: cloud_tasknet/responder.py (the Zenoh queryable)
    # lazy: loads zenoh and torch; only `fleet tasknet` registers this
    from cloud_tasknet import responder

    responder.register_serve(verbs.add_parser("serve", help="serve TaskNet proposals over Zenoh"))
