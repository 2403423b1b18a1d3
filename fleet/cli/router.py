"""`fleet router [--listen tcp/127.0.0.1:7447]`: run the fleet's Zenoh router until SIGINT/SIGTERM."""
from __future__ import annotations

import argparse
import sys


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", default=None, help="endpoint to listen on (default $FLEET_ROUTER or tcp/127.0.0.1:7447)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from perception_common.transport.router import run_router

    try:
        return run_router(args.listen)
    except ValueError as e:  # an endpoint that is not tcp/<host>:<port>
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # e.g. the port is taken
        print(f"error: router failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
