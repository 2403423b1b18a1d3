"""`fleet credentials init|issue|list|acl|sign|revoke`: the fleet CA, identities, the router's rules, signatures.

    fleet credentials init   [--root DIR] [--force]        CA + adapter-signing key (DIR/ca)
    fleet credentials issue  ROLE ID [--root DIR] [--days N] [--host NAME] [--force]
                                                           DIR/identities/ROLE.ID (give it to that process)
    fleet credentials list   [--root DIR]                  issued identities
    fleet credentials acl    [--root DIR]                  the router's access_control section (JSON)
    fleet credentials sign   ROBOT VERSION [--root DIR] [--registry-url URL] [--artifact-root DIR]
                                                           sign a version registered by hand (`fleet registry
                                                           register`): workers sign theirs themselves
    fleet credentials revoke ROLE.ID | signing-key [--root DIR]
                                                           deny an identity from the router's next start, or
                                                           revoke the signing key (a new one replaces it);
                                                           the list goes into every identity folder

ROLE: router, orchestrator, worker, responder, robot, observer, ros. Private keys are written 0600.
The router reads DIR at start (`fleet router --credentials DIR`), so restart it after issuing
a new robot. Exit codes: 0 ok, 2 bad input (unknown role, bad id, existing CA or identity, no
fleet key), 3 unknown robot or version (sign).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from adapter_registry import DEFAULT_URL
from fleet.security.access_control import access_control_for_root
from fleet.security.credentials import (
    SIGNING_KEY,
    CredentialsError,
    init_fleet,
    issue,
    list_identities,
    revocations,
    revoke,
)
from fleet.security.signatures import AdapterSigner
from perception_common.transport.security import SIGNING_PRIVATE_FILE

__all__ = ["DEFAULT_ROOT", "register"]

DEFAULT_ROOT = "fleet-data/credentials"


def register(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("init", help="create the fleet CA and adapter-signing key")
    p.add_argument("--force", action="store_true", help="replace an existing CA (and drop every identity it issued)")
    p.add_argument("--days", type=int, default=3650, help="CA validity in days (default 3650)")
    p.set_defaults(func=_init)
    p = verbs.add_parser("issue", help="issue an identity (certificate + key) for one process")
    p.add_argument("role", help="router | orchestrator | worker | responder | robot | observer | ros")
    p.add_argument("id", help="the robot / worker / responder id (A-Z a-z 0-9 _ -); 'main' for the router and orchestrator")
    p.add_argument("--days", type=int, default=365, help="certificate validity in days (default 365)")
    p.add_argument("--host", action="append", default=[], help="router only: another host name or IP its certificate names")
    p.add_argument("--force", action="store_true", help="re-issue an existing identity")
    p.set_defaults(func=_issue)
    p = verbs.add_parser("list", help="list the issued identities")
    p.set_defaults(func=_list)
    p = verbs.add_parser("acl", help="print the router's generated access_control section")
    p.set_defaults(func=_acl)
    p = verbs.add_parser("sign", help="sign a registered adapter version with the fleet key (robots install only signed ones)")
    p.add_argument("robot", help="robot id")
    p.add_argument("version", type=int, help="registered version number")
    p.add_argument("--registry-url", default=DEFAULT_URL, help=f"registry (default {DEFAULT_URL})")
    p.add_argument("--artifact-root", default="fleet-data/artifacts", help="artifact store (default fleet-data/artifacts)")
    p.set_defaults(func=_sign)
    p = verbs.add_parser("revoke", help="revoke an identity (ROLE.ID) or the fleet signing key (signing-key)")
    p.add_argument("id", help=f"an identity's common name, e.g. robot.r1 or worker.w2, or {SIGNING_KEY!r}")
    p.set_defaults(func=_revoke)
    for sub in verbs.choices.values():
        sub.add_argument("--root", default=DEFAULT_ROOT, help=f"credentials root (default {DEFAULT_ROOT})")


def _guard(fn):
    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except CredentialsError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    return run


@_guard
def _init(args: argparse.Namespace) -> int:
    ca = init_fleet(args.root, days=args.days, force=args.force)
    print(f"fleet CA and adapter-signing key in {ca} (private keys 0600)")
    return 0


@_guard
def _issue(args: argparse.Namespace) -> int:
    folder = issue(args.root, args.role, args.id, days=args.days, hosts=tuple(args.host), force=args.force)
    print(f"{args.role}.{args.id}: {folder} (pass it as --credentials; restart the router to apply its rules)")
    return 0


@_guard
def _list(args: argparse.Namespace) -> int:
    revoked = revocations(args.root).identities
    for ref in list_identities(args.root):
        print(f"{ref.role:12} {ref.id}" + ("  (revoked)" if ref.common_name in revoked else ""))
    return 0


@_guard
def _revoke(args: argparse.Namespace) -> int:
    listed = revoke(args.root, args.id)
    if args.id == SIGNING_KEY:
        print(f"signing key revoked ({len(listed.signing_keys)} revoked in all); a new one is in {args.root}/ca and every "
              "identity folder: robots refuse adapters signed with the old one (copy the folders to hosts elsewhere)")
    else:
        print(f"{args.id} revoked: denied from the router's next start (restart `fleet router --credentials {args.root}`)")
    return 0


@_guard
def _acl(args: argparse.Namespace) -> int:
    print(json.dumps(access_control_for_root(args.root), indent=1))
    return 0


@_guard
def _sign(args: argparse.Namespace) -> int:
    from fleet.services.registry_access import open_registry, open_signatures

    key = Path(args.root) / "ca" / SIGNING_PRIVATE_FILE
    if not key.is_file():
        print(f"error: no fleet signing key at {key} (run `fleet credentials init` first)", file=sys.stderr)
        return 2
    store = open_registry(args.registry_url, args.artifact_root)
    try:
        try:
            version = store.get_version(args.robot, args.version)
        except LookupError as e:
            print(f"error: {e}", file=sys.stderr)
            return 3
        signatures = open_signatures(args.artifact_root, args.registry_url)
        try:
            AdapterSigner(key, signatures).sign_version(version)
        finally:
            signatures.close()
    finally:
        store.close()
    print(f"signed {args.robot} v{args.version} (sha256 {version.artifact_sha256[:12]})")
    return 0
