"""Mutual TLS settings for the fleet's Zenoh sessions, read from an identity folder.

An identity folder (written by `fleet credentials issue`, see fleet/security/credentials.py)
holds what one process needs to join the fleet::

    ca.pem            the fleet CA certificate (trust anchor for the router and for peers)
    cert.pem          this identity's certificate, signed by the fleet CA; its common name is
                      "<role>.<id>" (e.g. "robot.r1"): the router's access_control matches it
    key.pem           this identity's private key (mode 0600)
    fleet-signing.pub the fleet's Ed25519 adapter-signing public key (every identity)
    fleet-signing.key the fleet's Ed25519 adapter-signing private key (workers only, mode 0600)
    revoked.json      the fleet's revocation list, when anything was revoked (``Revocations``):
                      revoked identities (common names) and signing keys (fingerprints)

A process with an identity connects to a ``tls/127.0.0.1:<port>`` endpoint and presents its
certificate (mutual TLS); the router refuses any session without a certificate from the fleet
CA, then applies its access_control rules to the certificate's common name. The facts about
Zenoh 1.10.2 this relies on are in docs/security.md.

An empty identity ("") means plain TCP with no authentication: only for unit tests that do not
exercise security. Every shipped default (demo, `fleet credentials` workflow) uses identities.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

__all__ = ["CA_FILE", "CERT_FILE", "KEY_FILE", "SIGNING_PUBLIC_FILE", "SIGNING_PRIVATE_FILE", "REVOCATION_FILE",
           "Revocations", "load_revocations", "IdentityError", "Identity", "load_identity", "SECURE_PROTOCOLS", "check_endpoint_security",
           "client_tls", "router_tls"]

CA_FILE = "ca.pem"
CERT_FILE = "cert.pem"
KEY_FILE = "key.pem"
SIGNING_PUBLIC_FILE = "fleet-signing.pub"
SIGNING_PRIVATE_FILE = "fleet-signing.key"
REVOCATION_FILE = "revoked.json"


class IdentityError(ValueError):
    """An identity folder that is missing a file or does not fit the endpoint."""


@dataclass(frozen=True)
class Revocations:
    """What the fleet revoked (`fleet credentials revoke`, fleet/security/credentials.py):
    identities by certificate common name ("robot.r1"), adapter-signing keys by fingerprint
    (perception_common/transport/adapter_signature.py ``key_fingerprint``)."""

    identities: frozenset[str] = frozenset()
    signing_keys: frozenset[str] = frozenset()

    def to_json(self) -> str:
        return json.dumps({"identities": sorted(self.identities), "signing_keys": sorted(self.signing_keys)}, indent=1)


def load_revocations(path: str | Path) -> Revocations:
    """The revocation list at ``path`` (none revoked when there is no file). A file that is not
    a revocation list raises IdentityError: a reader must fail closed, not read "nothing"."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return Revocations()
    except (OSError, ValueError) as e:
        raise IdentityError(f"revocation list {path} unreadable: {e}") from None
    lists: list[list[str]] = []
    for name in ("identities", "signing_keys"):
        value = doc.get(name) if isinstance(doc, dict) else None
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise IdentityError(f"revocation list {path} must hold lists 'identities' and 'signing_keys' of strings")
        lists.append(value)
    return Revocations(frozenset(lists[0]), frozenset(lists[1]))


@dataclass(frozen=True)
class Identity:
    """The files of one identity folder (paths, checked to exist)."""

    folder: Path
    ca: Path
    cert: Path
    key: Path


def load_identity(folder: str | Path) -> Identity:
    folder = Path(folder)
    files = {name: folder / name for name in (CA_FILE, CERT_FILE, KEY_FILE)}
    missing = [name for name, p in files.items() if not p.is_file()]
    if missing:
        raise IdentityError(f"identity folder {str(folder)!r} lacks {', '.join(missing)} (create it with `fleet credentials issue`)")
    return Identity(folder, files[CA_FILE], files[CERT_FILE], files[KEY_FILE])


# QUIC always runs TLS 1.3 and takes the same transport.link.tls settings (docs/deployment.md).
SECURE_PROTOCOLS = ("tls/", "quic/")


def check_endpoint_security(endpoint: str, identity: Identity | None) -> None:
    """A tls/ (or quic/) endpoint needs an identity and an identity needs a tls/ (or quic/)
    endpoint: a secured process never falls back to plain TCP by a typo in its configuration."""
    if identity is not None and not endpoint.startswith(SECURE_PROTOCOLS):
        raise IdentityError(f"credentials are set, so the endpoint must be tls/<host>:<port> or quic/<host>:<port>, got {endpoint!r}")
    if identity is None and endpoint.startswith(SECURE_PROTOCOLS):
        raise IdentityError(f"endpoint {endpoint!r} is TLS: give the process its credentials (an identity folder)")


def _tls(identity: Identity, side: str) -> dict:
    """Trust the fleet CA, require mutual TLS, and present our certificate on ``side``
    ("connect" for a client, "listen" for the router)."""
    return {"root_ca_certificate": str(identity.ca), "enable_mtls": True,
            f"{side}_certificate": str(identity.cert), f"{side}_private_key": str(identity.key)}


def client_tls(identity: Identity) -> dict:
    """``transport.link.tls`` of a client. The router's certificate names 127.0.0.1 and
    localhost (fleet/security/credentials.py), so its name is checked too."""
    return {**_tls(identity, "connect"), "verify_name_on_connect": True}


def router_tls(identity: Identity, connects: bool = False) -> dict:
    """``transport.link.tls`` of the router: present its certificate, require the clients'.
    ``connects``: it also dials other routers (the mesh), as a TLS client presenting the same
    certificate and checking theirs against the endpoint's host."""
    tls = _tls(identity, "listen")
    if connects:
        tls.update({f"connect_{k}": str(v) for k, v in (("certificate", identity.cert), ("private_key", identity.key))})
        tls["verify_name_on_connect"] = True
    return tls
