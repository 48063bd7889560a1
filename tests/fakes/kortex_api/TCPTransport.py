"""Fake: see kortex_api._fake."""

from kortex_api._fake import TCPTransport  # noqa: F401
