"""Fleet credentials (CA, identities, file modes), the generated access-control rules, the
adapter signature, and the TLS settings of the Zenoh configs."""
from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.x509.oid import NameOID
from safetensors.numpy import save

from adapter_registry.opening import open_store
from adapter_registry.signatures import LocalSignatureStore
from fleet.cli.main import main
from fleet.security import credentials as creds
from fleet.security.access_control import access_control
from fleet.security.credentials import IdentityRef
from perception_common.transport import zenoh_config
from perception_common.transport.adapter_signature import (
    SignatureError,
    load_private_key,
    load_public_key,
    sign_adapter,
    verify_adapter,
)
from perception_common.transport.security import IdentityError


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_init_and_issue_write_private_keys_0600(tmp_path):
    root = tmp_path / "c"
    creds.init_fleet(root)
    robot = creds.issue(root, "robot", "r1")
    worker = creds.issue(root, "worker", "w1")
    router = creds.issue(root, "router", "main", hosts=("fleet.local",))
    for key in (root / "ca" / "ca.key", root / "ca" / "fleet-signing.key", robot / "key.pem", worker / "key.pem",
                worker / "fleet-signing.key", router / "key.pem"):
        assert _mode(key) == 0o600, key
    assert _mode(root) == 0o700 and _mode(robot) == 0o700
    assert not (robot / "fleet-signing.key").exists()  # only workers sign
    assert (robot / "fleet-signing.pub").read_bytes() == (root / "ca" / "fleet-signing.pub").read_bytes()
    cert = x509.load_pem_x509_certificate((robot / "cert.pem").read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "robot.r1"
    cert.verify_directly_issued_by(x509.load_pem_x509_certificate((root / "ca" / "ca.pem").read_bytes()))
    sans = x509.load_pem_x509_certificate((router / "cert.pem").read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert {str(n.value) for n in sans} == {"127.0.0.1", "localhost", "fleet.local"}
    assert [r.common_name for r in creds.list_identities(root)] == ["robot.r1", "router.main", "worker.w1"]


def test_credentials_refuse_bad_input_and_overwrites(tmp_path):
    root = tmp_path / "c"
    with pytest.raises(creds.CredentialsError, match="no fleet CA"):
        creds.issue(root, "robot", "r1")
    creds.init_fleet(root)
    with pytest.raises(creds.CredentialsError, match="already holds"):
        creds.init_fleet(root)
    for role, ident in (("admin", "r1"), ("robot", "r/1"), ("robot", "*"), ("robot", "")):
        with pytest.raises(creds.CredentialsError):
            creds.issue(root, role, ident)
    first = (creds.issue(root, "robot", "r1") / "cert.pem").read_bytes()
    with pytest.raises(creds.CredentialsError, match="exists already"):
        creds.issue(root, "robot", "r1")
    assert (creds.issue(root, "robot", "r1", force=True) / "cert.pem").read_bytes() != first
    # identities of a replaced CA are dropped with it
    creds.init_fleet(root, force=True)
    assert creds.list_identities(root) == []


def test_credentials_cli(tmp_path, capsys):
    root = str(tmp_path / "c")
    assert main(["credentials", "init", "--root", root]) == 0
    assert main(["credentials", "issue", "robot", "r1", "--root", root]) == 0
    assert main(["credentials", "issue", "robot", "r1", "--root", root]) == 2
    assert main(["credentials", "issue", "pirate", "p", "--root", root]) == 2
    capsys.readouterr()
    assert main(["credentials", "list", "--root", root]) == 0
    assert capsys.readouterr().out.split() == ["robot", "r1"]
    assert main(["credentials", "acl", "--root", root]) == 0
    acl = json.loads(capsys.readouterr().out)
    assert acl["subjects"] == [{"id": "robot.r1", "cert_common_names": ["robot.r1"]}]


def test_access_control_scopes_each_role():
    ids = [IdentityRef("robot", "r1"), IdentityRef("orchestrator", "main"), IdentityRef("worker", "w1"),
           IdentityRef("responder", "t1"), IdentityRef("observer", "o"), IdentityRef("router", "main")]
    acl = access_control(ids)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])  # Zenoh refuses repeated ids
    assert [s["id"] for s in acl["subjects"]] == ["robot.r1", "orchestrator.main", "worker.w1", "responder.t1", "observer.o",
                                                 "router.main"]
    by_role = {p["subjects"][0]: [r for r in acl["rules"] if r["id"] in p["rules"]] for p in acl["policies"]}

    def allowed(cn, message, flow):
        return {k for r in by_role[cn] if message in r["messages"] and flow in r["flows"] for k in r["key_exprs"]}

    # a robot sends and asks only on its own keys (plus TaskNet queries and the orchestrator's presence)
    # ... and its ROS 2 output: the topics of its namespace /r1/... on domain 0 (docs/ros2.md)
    assert all(k.startswith("fleet/robot/r1/") for k in allowed("robot.r1", "put", "ingress") - {"0/r1/**"})
    assert "0/r1/**" in allowed("robot.r1", "put", "ingress")
    assert allowed("robot.r1", "liveliness_token", "ingress") == {
        "fleet/presence/robot/r1", "@ros2_lv/0/*/*/*/*/*/*/door_agent_r1", "@ros2_lv/0/*/*/*/*/*/*/door_agent_r1/**"}
    assert allowed("robot.r1", "query", "ingress") == {"fleet/robot/r1/onboard", "fleet/robot/r1/jobs", "fleet/robot/r1/adapter/fetch",
                                                       "fleet/robot/r1/adapter/onnx", "fleet/robot/r1/adapter/versions",
                                                       "fleet/tasknet/*/proposals"}
    assert allowed("robot.r1", "declare_queryable", "ingress") == set()
    assert "fleet/robot/r1/adapter/champion" not in allowed("robot.r1", "put", "ingress")
    assert "fleet/robot/r1/adapter/champion" in allowed("robot.r1", "put", "egress")
    # only the orchestrator declares onboard / fetch queryables, only workers (promotions) and the
    # orchestrator (alias moves: rollbacks) put champions, only responders declare proposals queryables
    declaring = {cn for cn in by_role for k in allowed(cn, "declare_queryable", "ingress") if not cn.startswith("router.")}
    assert declaring == {"orchestrator.main", "responder.t1"}
    assert allowed("responder.t1", "declare_queryable", "ingress") == {"fleet/tasknet/t1/proposals"}
    assert {cn for cn in by_role if "fleet/robot/*/adapter/champion" in allowed(cn, "put", "ingress")} == {"worker.w1",
                                                                                                         "orchestrator.main"}
    # another router of the mesh: the whole key space both ways, and only that (docs/deployment.md)
    assert allowed("router.main", "declare_queryable", "ingress") == allowed("router.main", "put", "egress") == {"fleet/**"}
    assert allowed("observer.o", "put", "ingress") == set() and allowed("observer.o", "query", "ingress") == set()


def test_adapter_signature_binds_robot_version_and_bytes(tmp_path):
    creds.init_fleet(tmp_path)
    key = load_private_key(tmp_path / "ca" / "fleet-signing.key")
    pub = load_public_key(tmp_path / "ca" / "fleet-signing.pub")
    sha = "ab" * 32
    sig = sign_adapter(key, "r1", 3, sha)
    verify_adapter(pub, "r1", 3, sha, sig)
    verify_adapter(pub, "r1", 3, sha.upper(), sig)  # hex case does not matter
    for robot, version, digest, s in (("r2", 3, sha, sig), ("r1", 4, sha, sig), ("r1", 3, "cd" * 32, sig), ("r1", 3, sha, None),
                                      ("r1", 3, sha, "not base64!"), ("r1", 3, sha, sign_adapter(Ed25519PrivateKey.generate(), "r1", 3, sha))):
        with pytest.raises(SignatureError):
            verify_adapter(pub, robot, version, digest, s)
    with pytest.raises(SignatureError):
        load_public_key(tmp_path / "ca" / "ca.pem")  # a certificate is not the signing key


def test_zenoh_configs_with_credentials(tmp_path):
    creds.init_fleet(tmp_path)
    robot = str(creds.issue(tmp_path, "robot", "r1"))
    router = str(creds.issue(tmp_path, "router", "main"))
    cfg = json.loads(zenoh_config.client_config_json("tls/127.0.0.1:7000", credentials=robot))
    assert cfg["connect"]["endpoints"] == ["tls/127.0.0.1:7000"]
    assert cfg["scouting"]["multicast"]["enabled"] is False and cfg["scouting"]["gossip"]["enabled"] is False
    tls = cfg["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["connect_certificate"].endswith("robot.r1/cert.pem")
    rcfg = json.loads(zenoh_config.router_config_json("tls/127.0.0.1:7000", router, {"enabled": True}))
    assert rcfg["listen"]["endpoints"] == ["tls/127.0.0.1:7000"] and rcfg["access_control"] == {"enabled": True}
    zenoh_config.client_config("tls/127.0.0.1:7000", credentials=robot)  # Zenoh accepts both
    zenoh_config.router_config("tls/127.0.0.1:7000", router, {"enabled": False})
    with pytest.raises(IdentityError, match="must be tls"):
        zenoh_config.client_config_json("tcp/127.0.0.1:7000", credentials=robot)
    with pytest.raises(IdentityError, match="give the process its credentials"):
        zenoh_config.client_config_json("tls/127.0.0.1:7000")
    with pytest.raises(IdentityError, match="lacks"):
        zenoh_config.client_config_json("tls/127.0.0.1:7000", credentials=str(tmp_path / "nowhere"))


def test_sign_a_version_registered_by_hand(tmp_path):
    root, art, url = str(tmp_path / "c"), str(tmp_path / "art"), f"sqlite:///{tmp_path / 'reg.db'}"
    args = ["--root", root, "--registry-url", url, "--artifact-root", art]
    assert main(["credentials", "sign", "r1", "1", *args]) == 2  # no fleet key yet
    creds.init_fleet(root)
    store = open_store(url, art)
    try:
        store.ensure_robot("r1")
        ver = store.register_version("r1", save({"w": np.zeros(4, np.float32)}), metrics={})
    finally:
        store.close()
    assert LocalSignatureStore(art).get("r1", 1, ver.artifact_sha256) is None
    assert main(["credentials", "sign", "r1", "1", *args]) == 0
    sig = LocalSignatureStore(art).get("r1", 1, ver.artifact_sha256)
    verify_adapter(load_public_key(tmp_path / "c" / "ca" / "fleet-signing.pub"), "r1", 1, ver.artifact_sha256, sig)
    assert LocalSignatureStore(art).get("r1", 1, "0" * 64) is None  # a signature is only handed out for its own bytes
    assert main(["credentials", "sign", "r1", "7", *args]) == 3


def test_ros_rules_cover_the_ros_domains_and_only_ros_named_robots():
    ids = [IdentityRef("robot", "r1"), IdentityRef("robot", "r-2"), IdentityRef("ros", "viewer")]
    acl = access_control(ids, ros_domains=(0, 7))
    by_cn = {p["subjects"][0]: [r for r in acl["rules"] if r["id"] in p["rules"]] for p in acl["policies"]}

    def allowed(cn, message, flow):
        return {k for r in by_cn[cn] if message in r["messages"] and flow in r["flows"] for k in r["key_exprs"]}

    assert {k for k in allowed("robot.r1", "put", "ingress") if not k.startswith("fleet/")} == {"0/r1/**", "7/r1/**"}
    # "r-2" is no ROS 2 name: mapping it to one could collide with another robot's, so it gets none
    assert all(k.startswith("fleet/") for k in allowed("robot.r-2", "put", "ingress") | allowed("robot.r-2", "liveliness_token", "ingress"))
    # the ros role reads the robots' ROS topics and the graph, announces only nodes and subscriptions
    assert allowed("ros.viewer", "declare_subscriber", "ingress") == {"0/r1/**", "7/r1/**"}
    assert allowed("ros.viewer", "put", "ingress") == set()
    assert allowed("ros.viewer", "declare_liveliness_subscriber", "ingress") == {"@ros2_lv/0/**", "@ros2_lv/7/**"}
    assert allowed("ros.viewer", "liveliness_token", "ingress") == {
        f"@ros2_lv/{d}/*/*/*/{kind}/**" for d in (0, 7) for kind in ("NN", "MS")}
    assert not any(k.startswith("fleet/") for r in by_cn["ros.viewer"] for k in r["key_exprs"])
