"""The security middleware's rules in process (a real serve: tests/e2e/test_serve_security.py)."""

from __future__ import annotations

import numpy as np
import pytest

from app.console.security import Access, _split_host, host_names, qr_pixels


def test_host_names_of_a_loopback_bind_are_the_loopback_names_only() -> None:
    assert host_names("127.0.0.1") == frozenset({"127.0.0.1", "localhost", "::1"})
    assert host_names("192.0.2.7", ["lab-pc.local"]) == frozenset({"192.0.2.7", "lab-pc.local"})
    assert {"localhost", "127.0.0.1"} <= host_names("0.0.0.0")


@pytest.mark.parametrize(
    ("header", "allowed"),
    [
        ("127.0.0.1:8000", True),
        ("LOCALHOST:8000", True),
        ("[::1]:8000", True),
        ("127.0.0.1:8001", False),
        ("127.0.0.1", False),  # port 80
        ("evil.example:8000", False),
        ("127.0.0.1.evil.example:8000", False),
        ("127.0.0.1:8000@evil", False),
        ("", False),
        ("[::1", False),
    ],
)
def test_host_header_must_name_the_server_and_its_port(header: str, allowed: bool) -> None:
    access = Access(host_names("127.0.0.1"), 8000)
    assert access.host_allowed(header) is allowed


def test_origins_are_the_hosts_at_the_port() -> None:
    access = Access(frozenset({"127.0.0.1", "::1"}), 8000)
    assert access.origins == frozenset({"http://127.0.0.1:8000", "http://[::1]:8000"})
    assert _split_host("[::1]:8000") == ("::1", 8000)


def test_roles_of_tokens() -> None:
    open_access = Access(frozenset({"127.0.0.1"}), 8000)
    assert open_access.role(None) == "console", "no token needed on loopback without --token"
    guarded = Access(frozenset({"127.0.0.1"}), 8000, "c" * 43, "t" * 43)
    assert guarded.role("c" * 43) == "console"
    assert guarded.role("t" * 43) == "tablet"
    assert (
        guarded.role("c" * 42) is None and guarded.role("") is None and guarded.role(None) is None
    )
    assert guarded.link("127.0.0.1", "/questionnaire", tablet=True).endswith("token=" + "t" * 43)


def test_the_tablet_qr_code_is_a_black_and_white_image() -> None:
    image = qr_pixels("http://127.0.0.1:8000/questionnaire?token=abc")
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.shape[0] == image.shape[1] and set(np.unique(image)) == {0, 255}
    assert (image[:20, :20] == 255).all(), "a quiet zone around the code"
