"""Fake: see kortex_api._fake."""

from kortex_api._fake import UDPTransport  # noqa: F401
