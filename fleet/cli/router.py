"""`fleet router [--listen ENDPOINT]... [--connect ENDPOINT]... [--credentials ROOT]`: run the fleet's Zenoh router until SIGINT/SIGTERM.

``--listen`` and ``--connect`` repeat (or take comma-separated endpoints). ``--connect`` makes
this router keep a link to another router (a building router to the cloud's: the mesh); the
link is re-dialled while the other router is unreachable.

With ``--credentials ROOT`` (a credentials root from `fleet credentials init`), the router
listens with mutual TLS as identity ``router.<--identity>`` and enforces the access-control
rules generated from every identity issued under ROOT (fleet/security/access_control.py);
the endpoint must then be ``tls/<host>:<port>``.
"""
from __future__ import annotations

import argparse
import sys

from fleet.security.access_control import access_control_for_root
from fleet.security.credentials import identity_folder
from perception_common.runtime.service_cli import add_service_flags, service_runtime
from perception_common.transport.router import run_router


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=None,
                        help="endpoint to listen on, repeatable (default $FLEET_ROUTER or tcp/127.0.0.1:7447)")
    parser.add_argument("--connect", action="append", default=None,
                        help="another router's endpoint to keep a link to (the mesh), repeatable")
    parser.add_argument("--lease-ms", type=int, default=None,
                        help="close a link silent this long (default Zenoh's 10000; 3000 for mesh routers: docs/deployment.md)")
    parser.add_argument("--credentials", default=None,
                        help="credentials root (fleet credentials init): mutual TLS + per-role access control")
    parser.add_argument("--identity", default="main", help="router identity id under the root (default main: router.main)")
    add_service_flags(parser)
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    credentials = access = None
    try:
        if args.credentials:
            credentials = str(identity_folder(args.credentials, "router", args.identity))
            access = access_control_for_root(args.credentials)
        with service_runtime(args, "router", args.identity):
            return run_router(args.listen, credentials=credentials, access_control=access, connect=args.connect,
                              lease_ms=args.lease_ms)
    except ValueError as e:  # an endpoint that is not tcp/<host>:<port>, missing credentials
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # e.g. the port is taken
        print(f"error: router failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
