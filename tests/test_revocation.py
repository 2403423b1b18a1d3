"""What executes is signed, and what is revoked is refused (issue 21): the signature covers the
version's ONNX digest, `fleet credentials revoke` takes an identity out of the router's
generated access control and makes robots refuse adapters signed with a revoked key."""
from __future__ import annotations

import hashlib
import json
import types

import pytest

from fleet.cli.main import main
from fleet.security import credentials as creds
from fleet.security.access_control import access_control_for_root
from fleet.security.signatures import AdapterSigner, onnx_digest
from perception_common.transport.adapter_signature import (
    DOMAIN_V1,
    SignatureError,
    key_fingerprint,
    load_private_key,
    load_public_key,
    sign_adapter,
    verify_adapter,
)
from perception_common.transport.security import REVOCATION_FILE, SIGNING_PRIVATE_FILE, SIGNING_PUBLIC_FILE
from robot_agent.adapter_trust import UntrustedAdapter, trust_from_credentials

SHA = hashlib.sha256(b"adapter").hexdigest()
ONNX = hashlib.sha256(b"onnx").hexdigest()


class _Store:
    def __init__(self):
        self.saved = {}

    def put(self, robot_id, version, sha256, signature):
        self.saved[(robot_id, version)] = signature


def test_the_signature_covers_the_onnx(tmp_path):
    root = tmp_path / "c"
    creds.init_fleet(root)
    key, pub = load_private_key(root / "ca" / SIGNING_PRIVATE_FILE), load_public_key(root / "ca" / SIGNING_PUBLIC_FILE)
    version = types.SimpleNamespace(robot_id="r1", version=2, artifact_sha256=SHA, config={"onnx": {"sha256": ONNX}})
    assert onnx_digest(version) == ONNX
    sig = AdapterSigner(root / "ca" / SIGNING_PRIVATE_FILE, _Store()).sign_version(version)
    verify_adapter(pub, "r1", 2, SHA, sig, ONNX)
    for other in (None, hashlib.sha256(b"edited onnx").hexdigest()):  # no ONNX, or another one
        with pytest.raises(SignatureError, match="does not verify"):
            verify_adapter(pub, "r1", 2, SHA, sig, other)
    # a version signed before the worker exported ONNX (statement v1) still verifies, without an ONNX only
    old = __import__("base64").b64encode(key.sign(DOMAIN_V1 + json.dumps(
        {"robot": "r1", "sha256": SHA, "version": 2}, sort_keys=True, separators=(",", ":")).encode())).decode()
    verify_adapter(pub, "r1", 2, SHA, old)
    with pytest.raises(SignatureError):
        verify_adapter(pub, "r1", 2, SHA, old, ONNX)


def test_a_revoked_identity_leaves_the_generated_access_control(tmp_path, capsys):
    root = tmp_path / "c"
    creds.init_fleet(root)
    for role, ident in (("robot", "r1"), ("robot", "r2"), ("worker", "w1")):
        creds.issue(root, role, ident)
    names = lambda: {s["id"] for s in access_control_for_root(root)["subjects"]}  # noqa: E731
    assert {"robot.r1", "robot.r2", "worker.w1"} <= names()
    assert main(["credentials", "revoke", "robot.r1", "--root", str(root)]) == 0
    assert "robot.r1" not in names() and {"robot.r2", "worker.w1"} <= names()
    assert not [r for r in access_control_for_root(root)["rules"] if r["id"].startswith("robot.r1#")]
    assert main(["credentials", "list", "--root", str(root)]) == 0
    assert "r1  (revoked)" in capsys.readouterr().out
    # the list travels with every identity folder, and to folders issued later
    assert "robot.r1" in json.loads((creds.identity_folder(root, "robot", "r2") / REVOCATION_FILE).read_text())["identities"]
    assert (creds.issue(root, "robot", "r3") / REVOCATION_FILE).is_file()
    assert main(["credentials", "revoke", "robot.bad/id", "--root", str(root)]) == 2
    assert "ROLE.ID" in capsys.readouterr().err


def test_robots_refuse_adapters_signed_with_a_revoked_key(tmp_path):
    root = tmp_path / "c"
    creds.init_fleet(root)
    robot = creds.issue(root, "robot", "r1")
    worker = creds.issue(root, "worker", "w1")
    old_key = load_private_key(worker / SIGNING_PRIVATE_FILE)
    old_sig = sign_adapter(old_key, "r1", 1, SHA)
    trust = trust_from_credentials(str(robot), "r1")
    trust.check_signature(1, SHA, old_sig)  # trusted until revoked
    creds.revoke(root, creds.SIGNING_KEY)
    revoked = json.loads((robot / REVOCATION_FILE).read_text())["signing_keys"]
    assert revoked == [key_fingerprint(old_key.public_key())]
    # the robot that still holds the old public key refuses at its next check (it re-reads the list)
    with pytest.raises(UntrustedAdapter) as e:
        trust.check_signature(1, SHA, old_sig)
    assert e.value.code == "revoked"
    # a robot started on the new trust bundle: the new key verifies, the old signatures do not
    fresh = trust_from_credentials(str(robot), "r1")
    new_key = load_private_key(worker / SIGNING_PRIVATE_FILE)
    assert key_fingerprint(new_key.public_key()) != revoked[0]
    fresh.check_signature(1, SHA, sign_adapter(new_key, "r1", 1, SHA))
    with pytest.raises(UntrustedAdapter):
        fresh.check_signature(1, SHA, old_sig)
    # an unreadable list fails closed
    (robot / REVOCATION_FILE).write_text("not json")
    with pytest.raises(UntrustedAdapter, match="unreadable"):
        fresh.check_signature(1, SHA, sign_adapter(new_key, "r1", 1, SHA))
