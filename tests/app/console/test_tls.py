"""serve --tls's certificate and the https origins and pointer role of the security checks."""

from __future__ import annotations

import ipaddress
import stat

from cryptography import x509

from app.console.security import Access
from app.console.tls import self_signed


def test_the_certificate_names_the_console_and_its_key_stays_private() -> None:
    files = self_signed(["127.0.0.1", "localhost", "lab-pc.local"])
    try:
        cert = x509.load_pem_x509_certificate(files.cert_path.read_bytes())
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert names.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]
        assert sorted(names.get_values_for_type(x509.DNSName)) == ["lab-pc.local", "localhost"]
        assert stat.S_IMODE(files.key_path.stat().st_mode) == 0o600
        assert stat.S_IMODE(files.directory.stat().st_mode) == 0o700
        assert len(files.fingerprint_sha256.split(":")) == 32
    finally:
        files.remove()
    assert not files.directory.exists()


def test_https_origins_links_and_the_pointer_role() -> None:
    access = Access(frozenset({"127.0.0.1"}), 8443, "c" * 43, "t" * 43, "p" * 43, "https")
    assert access.origins == frozenset({"https://127.0.0.1:8443"})
    assert access.link("127.0.0.1", "/pointer", pointer=True) == (
        "https://127.0.0.1:8443/pointer?token=" + "p" * 43
    )
    assert access.role("p" * 43) == "pointer" and access.role("t" * 43) == "tablet"
    assert access.role("x" * 43) is None
    assert access.cookie_for("pointer") == "wand_pointer_8443"
