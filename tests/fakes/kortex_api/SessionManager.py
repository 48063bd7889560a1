"""Fake: see kortex_api._fake."""

from kortex_api._fake import SessionManager  # noqa: F401
