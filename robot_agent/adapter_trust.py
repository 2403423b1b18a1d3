"""What a robot checks before it installs an adapter, beyond its sha256.

1. The fleet's signature of (this robot's id, the version, the sha256 of the bytes, the sha256
   of its ONNX) verifies with the fleet's public key
   (perception_common/transport/adapter_signature.py), and that key is not on the revocation
   list in the robot's identity folder (``revoked.json``, re-read at every check, so a list
   copied there takes effect at the next install or start; docs/security.md). Only workers
   hold the signing key, so neither a rogue session nor a compromised router can make an
   adapter a robot accepts; another robot's signed adapter fails on the robot id.
2. The registry lists that version with that sha256 for this robot: the agent asks the
   orchestrator on keys.adapter_versions(robot) (fleet/services/adapter_listing.py). A version
   that was signed but is not in the registry is refused; so is one when nobody answers.

A cached adapter is checked again (signature only: it must work with the orchestrator
unreachable) every time the agent starts, so an adapter that got into the cache by any other
way than a verified fetch is not loaded.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from perception_common.transport import keys, wire
from perception_common.transport.adapter_signature import (
    SignatureError,
    key_fingerprint,
    load_public_key,
    verify_adapter,
)
from perception_common.transport.security import REVOCATION_FILE, SIGNING_PUBLIC_FILE, IdentityError, load_revocations

__all__ = ["UntrustedAdapter", "AdapterTrust", "trust_from_credentials"]


class UntrustedAdapter(RuntimeError):
    """An adapter that failed a trust check (``code``: 'signature', 'revoked', 'not_listed' or
    'onnx_digest')."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class AdapterTrust:
    def __init__(self, public_key: Any, robot_id: str, timeout_s: float = 5.0, revocations: str | Path | None = None):
        self.public_key = public_key
        self.fingerprint = None if public_key is None else key_fingerprint(public_key)
        self.robot_id = keys.check_id(robot_id, "robot id")
        self.timeout_s = timeout_s
        self.revocations = None if revocations is None else Path(revocations)

    def check_key(self) -> None:
        """UntrustedAdapter('revoked') when the revocation list names the fleet's signing key
        (or cannot be read: fail closed)."""
        if self.revocations is None:
            return
        try:
            revoked = load_revocations(self.revocations).signing_keys
        except IdentityError as e:
            raise UntrustedAdapter("revoked", str(e)) from None
        if self.fingerprint in revoked:
            raise UntrustedAdapter("revoked", f"the fleet signing key {self.fingerprint[:16]} is revoked ({self.revocations})")

    def check_signature(self, version: int, sha256: str, signature: str | None, onnx_sha256: str | None = None) -> None:
        self.check_key()
        try:
            verify_adapter(self.public_key, self.robot_id, version, sha256, signature, onnx_sha256)
        except SignatureError as e:
            raise UntrustedAdapter("signature", str(e)) from None

    def listed_versions(self, session: Any) -> dict[int, str]:
        """{version: sha256} the registry lists for this robot (raises UntrustedAdapter when
        the listing cannot be had: the check fails closed)."""
        key = keys.adapter_versions(self.robot_id)
        replies = list(session.get(key, payload=wire.encode(wire.AdapterVersionsQuery(self.robot_id)), timeout=self.timeout_s))
        if not replies:
            raise UntrustedAdapter("not_listed", f"no registry listing answers on {key}")
        r = replies[0]
        try:
            msg = wire.decode((r.ok or r.err).payload.to_bytes(), (wire.AdapterVersionList, wire.ErrorReply))
        except wire.WireError as e:
            raise UntrustedAdapter("not_listed", f"bad registry listing: {e}") from None
        if isinstance(msg, wire.ErrorReply) or msg.robot_id != self.robot_id:
            raise UntrustedAdapter("not_listed", f"registry listing refused: {getattr(msg, 'message', 'wrong robot')}")
        return {int(v["version"]): v["sha256"] for v in msg.versions}

    def check(self, session: Any, version: int, sha256: str, signature: str | None, onnx_sha256: str | None = None) -> None:
        """Both checks for an adapter fetched just now; raises UntrustedAdapter."""
        self.check_signature(version, sha256, signature, onnx_sha256)
        if self.listed_versions(session).get(int(version)) != sha256:
            raise UntrustedAdapter("not_listed", f"the registry does not list adapter v{version} "
                                                 f"(sha256 {sha256[:12]}) for robot {self.robot_id!r}")


def trust_from_credentials(credentials: str, robot_id: str) -> AdapterTrust | None:
    """The trust checks of a robot whose identity folder is ``credentials`` (its
    fleet-signing.pub); None without credentials (an unsecured test fleet)."""
    if not credentials:
        return None
    path = Path(credentials) / SIGNING_PUBLIC_FILE
    if not path.is_file():
        raise FileNotFoundError(f"fleet signing public key {path} not found (see `fleet credentials issue robot ID`)")
    return AdapterTrust(load_public_key(path), robot_id, revocations=Path(credentials) / REVOCATION_FILE)
