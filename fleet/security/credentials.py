"""The fleet's credentials: a CA, an adapter-signing key, and one identity per process.

Layout of a credentials root (`fleet credentials init ROOT`, `fleet credentials issue ...`)::

    ROOT/ca/ca.pem                 fleet CA certificate (ECDSA P-256, self-signed)
    ROOT/ca/ca.key                 its private key                                    0600
    ROOT/ca/fleet-signing.key      the fleet's Ed25519 adapter-signing key            0600
    ROOT/ca/fleet-signing.pub      its public key
    ROOT/revoked.json              the revocation list (`fleet credentials revoke`), when anything is revoked
    ROOT/identities/<role>.<id>/   one identity folder (perception_common/transport/security.py):
        ca.pem cert.pem key.pem (0600) fleet-signing.pub [fleet-signing.key (0600), workers only]
        [revoked.json: a copy of the root's, written into every folder at each revocation]

Revocation (``revoke``, docs/security.md): an identity's common name goes on the list, and the
router's generated access control leaves it out from its next start (default deny: it can
connect, but do nothing). Revoking the signing key puts its fingerprint on the list and
replaces it with a new one (copied into every identity folder, workers get the private key);
robots refuse every adapter signed with a revoked key, cached ones included, as soon as their
folder holds the list (robot_agent/adapter_trust.py reads it at every check).

Every file is written with mode 0600 and every folder (``identities/`` and the root included)
with 0700, whatever the umask (perception_common/private_files.py). A certificate's common name is "<role>.<id>"; the router's access control
(fleet/security/access_control.py) gives that name its role's rules. TLS certificates are
ECDSA P-256 (rustls, which Zenoh uses, accepts it and Ed25519; docs/security.md).

Roles: router, orchestrator, worker, responder, robot, observer (read-only: job status,
detections, health, presence; the demo's own session), ros (a read-only ROS 2 node on rmw_zenoh:
the robots' ROS topics and the ROS graph; docs/ros2.md).
"""
from __future__ import annotations

import datetime
import ipaddress
import shutil
from dataclasses import dataclass
from pathlib import Path

from perception_common.private_files import private_dir, write_private
from perception_common.transport import keys
from perception_common.transport.adapter_signature import key_fingerprint, load_public_key
from perception_common.transport.security import (
    CA_FILE,
    CERT_FILE,
    KEY_FILE,
    REVOCATION_FILE,
    SIGNING_PRIVATE_FILE,
    SIGNING_PUBLIC_FILE,
    IdentityError,
    Revocations,
    load_revocations,
)

__all__ = ["ROLES", "DEFAULT_DAYS", "ROUTER_HOSTS", "SIGNING_KEY", "CredentialsError", "IdentityRef", "parse_common_name",
           "identity_folder", "init_fleet", "issue", "list_identities", "revocations", "revoke"]

SIGNING_KEY = "signing-key"  # what `fleet credentials revoke` names the fleet's adapter-signing key by

ROLES = ("router", "orchestrator", "worker", "responder", "robot", "observer", "ros")
DEFAULT_DAYS = 365
# Names the router's certificate is valid for (clients check it against the endpoint's host).
ROUTER_HOSTS = ("127.0.0.1", "localhost")


class CredentialsError(ValueError):
    """Bad role or id, an uninitialised root, or an identity that exists already."""


@dataclass(frozen=True)
class IdentityRef:
    role: str
    id: str

    @property
    def common_name(self) -> str:
        return f"{self.role}.{self.id}"


def parse_common_name(cn: str) -> IdentityRef:
    role, _, ident = cn.partition(".")
    if role not in ROLES or not ident:
        raise CredentialsError(f"certificate common name {cn!r} is not <role>.<id>")
    return IdentityRef(role, keys.check_id(ident, f"{role} id"))


def identity_folder(root: str | Path, role: str, ident: str) -> Path:
    return Path(root) / "identities" / IdentityRef(role, ident).common_name


def _write_private(path: Path, data: bytes) -> None:
    """Create ``path`` with mode 0600 (atomically: a temporary file renamed into place)."""
    write_private(path, data)


def _write_public(path: Path, data: bytes) -> None:
    # Certificates and public keys are no secret, but an identity folder is one robot's or
    # service's own: 0600 like the rest (perception_common/private_files.py), whatever the umask.
    write_private(path, data)


def _mkdir_private(path: Path) -> None:
    private_dir(path)


def _pem_private(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def init_fleet(root: str | Path, name: str = "door-fleet", days: int = 10 * DEFAULT_DAYS, force: bool = False) -> Path:
    """Create the fleet CA and the adapter-signing key under ``root/ca``. Refuses to overwrite
    an existing CA unless ``force`` (which also removes every identity issued by the old one)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    root = Path(root)
    ca_dir = root / "ca"
    if (ca_dir / "ca.pem").exists():
        if not force:
            raise CredentialsError(f"{ca_dir} already holds a fleet CA (use --force to replace it and every identity)")
        shutil.rmtree(ca_dir)
        shutil.rmtree(root / "identities", ignore_errors=True)
    _mkdir_private(root)
    _mkdir_private(ca_dir)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{name} CA")])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_private(ca_dir / "ca.key", _pem_private(key))
    _write_public(ca_dir / CA_FILE, _pem_cert(cert))
    _new_signing_key(ca_dir)
    return ca_dir


def _new_signing_key(ca_dir: Path) -> None:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    signing = ed25519.Ed25519PrivateKey.generate()
    _write_private(ca_dir / SIGNING_PRIVATE_FILE, _pem_private(signing))
    _write_public(ca_dir / SIGNING_PUBLIC_FILE, signing.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))


def revocations(root: str | Path) -> Revocations:
    """The fleet's revocation list (empty when nothing was revoked)."""
    try:
        return load_revocations(Path(root) / REVOCATION_FILE)
    except IdentityError as e:
        raise CredentialsError(str(e)) from None


def revoke(root: str | Path, what: str) -> Revocations:
    """Revoke the identity ``what`` ("<role>.<id>", e.g. "robot.r1") or, with ``what`` =
    SIGNING_KEY, the fleet's adapter-signing key (replaced by a new one). The list is written
    to ``root`` and copied, with the signing key in force, into every identity folder under it."""
    root = Path(root)
    current = revocations(root)
    if what == SIGNING_KEY:
        pub = root / "ca" / SIGNING_PUBLIC_FILE
        if not pub.is_file() or not (root / "ca" / SIGNING_PRIVATE_FILE).is_file():
            raise CredentialsError(f"{root} holds no fleet signing key (the CA's host does: revoke it there)")
        new = Revocations(current.identities, current.signing_keys | {key_fingerprint(load_public_key(pub))})
        _new_signing_key(root / "ca")
    else:
        try:
            ref = parse_common_name(what)
        except ValueError as e:  # a bad id in the name
            raise CredentialsError(f"{e} (name an identity as ROLE.ID, or {SIGNING_KEY!r})") from None
        new = Revocations(current.identities | {ref.common_name}, current.signing_keys)
    _write_public(root / REVOCATION_FILE, new.to_json().encode())
    for folder in sorted((root / "identities").glob("*")):
        if (folder / CERT_FILE).is_file():
            _give_trust_bundle(root, folder, folder.name.startswith("worker."))
    return new


def _give_trust_bundle(root: Path, folder: Path, signs: bool) -> None:
    """The fleet's signing key in force and its revocation list, into an identity folder."""
    _write_public(folder / SIGNING_PUBLIC_FILE, (root / "ca" / SIGNING_PUBLIC_FILE).read_bytes())
    if signs:
        _write_private(folder / SIGNING_PRIVATE_FILE, (root / "ca" / SIGNING_PRIVATE_FILE).read_bytes())
    if (root / REVOCATION_FILE).is_file():
        _write_public(folder / REVOCATION_FILE, (root / REVOCATION_FILE).read_bytes())


def _load_ca(root: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import load_pem_private_key

    ca_dir = root / "ca"
    try:
        cert = x509.load_pem_x509_certificate((ca_dir / CA_FILE).read_bytes())
        key = load_pem_private_key((ca_dir / "ca.key").read_bytes(), password=None)
    except FileNotFoundError:
        raise CredentialsError(f"{root} holds no fleet CA: run `fleet credentials init {root}` first") from None
    return cert, key


def issue(root: str | Path, role: str, ident: str, days: int = DEFAULT_DAYS, hosts: tuple[str, ...] = (),
          force: bool = False) -> Path:
    """Issue the identity ``<role>.<ident>``: a key pair and a certificate signed by the fleet
    CA, in its own folder with the CA certificate and the fleet's signing public key (workers
    also get the signing private key). ``hosts``: extra names/IPs for a router certificate."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if role not in ROLES:
        raise CredentialsError(f"unknown role {role!r}: one of {', '.join(ROLES)}")
    try:
        keys.check_id(ident, f"{role} id")
    except ValueError as e:
        raise CredentialsError(str(e)) from None
    root = Path(root)
    ca_cert, ca_key = _load_ca(root)
    ref = IdentityRef(role, ident)
    folder = identity_folder(root, role, ident)
    if (folder / CERT_FILE).exists() and not force:
        raise CredentialsError(f"identity {ref.common_name} exists already in {folder} (use --force to re-issue it)")
    _mkdir_private(folder.parent)  # identities/: 0700 even if an older issue made it with the umask's mode
    _mkdir_private(folder)
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if role == "router" else [])
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ref.common_name)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if role == "router":
        names = []
        for h in (*ROUTER_HOSTS, *hosts):
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                names.append(x509.DNSName(h))
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    _write_private(folder / KEY_FILE, _pem_private(key))
    _write_public(folder / CERT_FILE, _pem_cert(cert))
    _write_public(folder / CA_FILE, (root / "ca" / CA_FILE).read_bytes())
    _give_trust_bundle(root, folder, role == "worker")
    return folder


def list_identities(root: str | Path) -> list[IdentityRef]:
    """The identities issued under ``root`` (read from their certificates' common names, and
    only those the fleet CA signed), sorted by common name."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.x509.oid import NameOID

    root = Path(root)
    try:  # the CA certificate only: a router host holds no CA private key (docs/deployment.md)
        ca_cert = x509.load_pem_x509_certificate((root / "ca" / CA_FILE).read_bytes())
    except FileNotFoundError:
        raise CredentialsError(f"{root} holds no fleet CA certificate: run `fleet credentials init {root}` first") from None
    out = []
    for cert_path in sorted((root / "identities").glob(f"*/{CERT_FILE}")):
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        try:
            cert.verify_directly_issued_by(ca_cert)
        except (InvalidSignature, ValueError, TypeError):
            continue  # left over from a replaced CA: the router would refuse it anyway
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        out.append(parse_common_name(str(cn)))
    return sorted(out, key=lambda r: r.common_name)
