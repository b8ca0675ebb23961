"""`vpm certs DIR`: a run's certificate authority and one key and certificate per process name.

Names: `world`, `coordinator`, `observer`, every agent of the scenario, and one per agent host's
router (`h1`, `h2`, ...; `vpm host --name`). Each certificate's common name is its process name,
which is what the routers' access-control lists check. Keys are EC P-256, written with mode 0600;
an existing folder is never overwritten. `check_credentials` is what every secure process runs
before it starts anything: a missing, expired, mismatched or foreign certificate is one line naming
the file.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from comms.keys import COORDINATOR, WORLD
from comms.secure import CA_FILE, NAMES_FILE, OBSERVER, Credentials

if TYPE_CHECKING:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

# cryptography is imported where a certificate is made or read: at module level it took 40 ms of
# every `vpm run` (the CLI names CertError) and of the world server's start-up (it reads the
# names file), secure or not.
VALID_DAYS = 365


class CertError(ValueError):
    """A certificate problem; str() is one line naming the file."""


def _name(cn: str) -> x509.Name:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def default_names(agents: Sequence[str], hosts: int) -> dict[str, list[str]]:
    return {
        "world": [WORLD],
        "readers": [COORDINATOR, OBSERVER],
        "agents": list(agents),
        "hosts": [f"h{i}" for i in range(1, hosts + 1)],
    }


def make_certs(directory: Path, names: dict[str, list[str]], days: int = VALID_DAYS) -> list[str]:
    """Write DIR/ca.pem (and ca.key), DIR/<name>.pem and DIR/<name>.key for every name, and
    DIR/names.json; returns the names. Raises CertError if DIR exists and is not empty."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    directory = Path(directory)
    if directory.exists() and any(directory.iterdir()):
        raise CertError(f"{directory}: exists and is not empty; certificates are never overwritten")
    directory.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(_name("vpm run CA"))
        .issuer_name(_name("vpm run CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    _write_key(directory / "ca.key", ca_key)
    _write_cert(directory / CA_FILE, ca)
    every = [n for group in names.values() for n in group]
    for cn in every:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(cn))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        _write_key(directory / f"{cn}.key", key)
        _write_cert(directory / f"{cn}.pem", cert)
    (directory / NAMES_FILE).write_text(json.dumps(names, indent=1) + "\n")
    return every


def read_names(directory: Path) -> dict[str, list[str]]:
    path = Path(directory) / NAMES_FILE
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CertError(f"{path}: cannot read the run's names (made by vpm certs): {e}") from None
    if not isinstance(data, dict) or not all(
        isinstance(v, list) and all(isinstance(n, str) for n in v) for v in data.values()
    ):
        raise CertError(f"{path}: expected lists of names by role")
    return {k: list(data.get(k, [])) for k in ("world", "readers", "agents", "hosts")}


def _load_cert(path: Path) -> x509.Certificate:
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise CertError(f"{path}: no such certificate (make them with vpm certs)") from None
    except (OSError, ValueError) as e:
        raise CertError(f"{path}: not a PEM certificate: {e}") from None


def check_credentials(creds: Credentials) -> None:
    """Raise CertError unless the CA, the process's certificate and its key are usable together:
    present, readable, in date, the key matching the certificate, the CA having signed it, and the
    common name being the process's name."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    ca = _load_cert(creds.ca)
    cert = _load_cert(creds.certificate)
    now = dt.datetime.now(dt.UTC)
    for path, c in ((creds.ca, ca), (creds.certificate, cert)):
        if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
            raise CertError(
                f"{path}: not valid now (valid {c.not_valid_before_utc:%Y-%m-%d} to "
                f"{c.not_valid_after_utc:%Y-%m-%d})"
            )
    try:
        ca.public_key().verify(
            cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm)
        )
    except (InvalidSignature, TypeError, ValueError):
        raise CertError(f"{creds.certificate}: not signed by the run's CA {creds.ca}") from None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names or names[0].value != creds.name:
        got = names[0].value if names else None
        raise CertError(f"{creds.certificate}: common name {got!r}, expected {creds.name!r}")
    try:
        key = serialization.load_pem_private_key(creds.key.read_bytes(), password=None)
    except FileNotFoundError:
        raise CertError(f"{creds.key}: no such key") from None
    except (OSError, ValueError, TypeError) as e:
        raise CertError(f"{creds.key}: not a usable private key: {e}") from None
    if key.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    ) != cert.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    ):
        raise CertError(f"{creds.key}: does not match the certificate {creds.certificate}")


def check_team(directory: Path, names: Sequence[str], agents: Sequence[str]) -> None:
    """Check the credentials of every process `names` that will run here, and that the folder's
    certificates were made for this team (`agents`); CertError names the file."""
    made_for = read_names(directory)["agents"]
    missing = [a for a in agents if a not in made_for]
    if missing:
        raise CertError(
            f"{Path(directory) / NAMES_FILE}: made for agents {', '.join(made_for) or 'none'}, "
            f"the run has {', '.join(missing)} too (make certificates for it: vpm certs DIR SCENARIO)"
        )
    for name in names:
        check_credentials(Credentials(directory, name))
