"""Fake: see kortex_api._fake."""

from kortex_api._fake import CreateSessionInfo  # noqa: F401
