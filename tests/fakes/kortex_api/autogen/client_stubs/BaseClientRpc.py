"""Fake: see kortex_api._fake."""

from kortex_api._fake import BaseClient  # noqa: F401
