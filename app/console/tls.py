"""``serve --tls``: a self-signed certificate made at start, for a secure origin.

Browsers give a page the device's orientation (and WebXR) only in a secure context: HTTPS, or
``localhost`` itself. A phone or a headset on the lab network reaches the console by its
address, so ``serve --tls`` serves HTTPS with a certificate generated here at every start (an
ECDSA P-256 key that never leaves a private 0700 directory, removed at exit), valid for the
names the console answers to. Its SHA-256 fingerprint is printed so the experimenter can check
it in the device's browser before accepting the warning about a self-signed certificate.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

#: How long a generated certificate is valid.
VALIDITY = datetime.timedelta(days=30)


@dataclass(frozen=True)
class TlsFiles:
    """The PEM files uvicorn serves with, and the certificate's SHA-256 fingerprint."""

    directory: Path
    cert_path: Path
    key_path: Path
    fingerprint_sha256: str

    def remove(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)


def _subject_names(hosts: Iterable[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in sorted(set(hosts)):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def self_signed(hosts: Iterable[str]) -> TlsFiles:
    """A new key and self-signed certificate for ``hosts`` (names and addresses) in a private
    temporary directory."""
    hosts = [h for h in hosts if h]
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "wand-teleop console")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + VALIDITY)
        .add_extension(x509.SubjectAlternativeName(_subject_names(hosts)), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False
        )
        .sign(key, hashes.SHA256())
    )
    directory = Path(tempfile.mkdtemp(prefix="wand-teleop-tls-"))  # mode 0700
    key_path = directory / "key.pem"
    cert_path = directory / "cert.pem"
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    fingerprint = cert.fingerprint(hashes.SHA256()).hex(":").upper()
    return TlsFiles(directory, cert_path, key_path, fingerprint)
