"""`fleet router [--listen ENDPOINT]... [--connect ENDPOINT]... [--credentials ROOT] [--config FILE]`: run the fleet's Zenoh
router until SIGINT/SIGTERM. Every RouterConfig field is a flag.

``--listen`` and ``--connect`` repeat (or take comma-separated endpoints). ``--connect`` makes
this router keep a link to another router (a building router to the cloud's: the mesh); the
link is re-dialled while the other router is unreachable.

With ``--credentials ROOT`` (a credentials root from `fleet credentials init`), the router
listens with mutual TLS as identity ``router.<--identity>`` and enforces the access-control
rules generated from every identity issued under ROOT (fleet/security/access_control.py);
the endpoint must then be ``tls/<host>:<port>``. ``--ros-domains`` names the ROS_DOMAIN_IDs on
which those rules grant the robots' ROS 2 output and the ros role (docs/ros2.md).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

from fleet.security.access_control import access_control_for_root
from fleet.security.credentials import identity_folder
from perception_common.config import add_config_flags, check_types, config_from_args, require, require_valid, setting
from perception_common.runtime.service_cli import add_service_flags, service_runtime
from perception_common.transport.keys import check_id
from perception_common.transport.router import run_router
from perception_common.transport.zenoh_config import parse_endpoints

__all__ = ["RouterConfig", "register"]


@dataclass
class RouterConfig:
    """Settings of `fleet router`: every field is a flag and a key of its ``--config`` file."""

    listen: str | None = setting(None, "endpoint(s) to listen on, comma-separated (none: $FLEET_ROUTER or tcp/127.0.0.1:7447)",
                                 repeatable=True)
    connect: str | None = setting(None, "other routers' endpoints to keep a link to (the mesh), comma-separated", repeatable=True)
    lease_ms: int | None = setting(None, "close a link silent this long (none: Zenoh's 10000; 3000 for mesh routers: docs/deployment.md)")
    credentials: str | None = setting(None, "credentials root (fleet credentials init): mutual TLS + per-role access control")
    identity: str = setting("main", "router identity id under the root (router.<identity>)")
    ros_domains: str = setting("0", 'ROS_DOMAIN_IDs (0-232) on which the access control grants ROS 2 keys, comma-separated ("" = none)',
                               repeatable=True)

    def ros_domain_ids(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.ros_domains.split(",") if d.strip())

    def __post_init__(self) -> None:
        check_types(self)
        for name in ("listen", "connect"):
            if getattr(self, name):
                require_valid(self, name, parse_endpoints)
        require(self, "lease_ms", self.lease_ms is None or self.lease_ms >= 1, "must be >= 1 or none")
        require_valid(self, "identity", lambda v: check_id(v, "router identity"))
        require(self, "ros_domains", all(d.strip().isdigit() and int(d) <= 232 for d in self.ros_domains.split(",") if d.strip()),
                "must be comma-separated integers in [0, 232]")


def register(parser: argparse.ArgumentParser) -> None:
    add_config_flags(parser, RouterConfig)
    add_service_flags(parser)
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    credentials = access = None
    try:
        config = config_from_args(RouterConfig, args)
        if config.credentials:
            credentials = str(identity_folder(config.credentials, "router", config.identity))
            access = access_control_for_root(config.credentials, config.ros_domain_ids())
    except (OSError, ValueError) as e:  # a bad setting (ConfigError), missing credentials
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        with service_runtime(args, "router", config.identity):
            return run_router(config.listen, credentials=credentials, access_control=access,
                              connect=parse_endpoints(config.connect) if config.connect else None, lease_ms=config.lease_ms)
    except ValueError as e:  # an endpoint the router cannot listen on
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # e.g. the port is taken
        print(f"error: router failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
