"""Fake: see kortex_api._fake."""

from kortex_api._fake import BaseCyclicClient  # noqa: F401
