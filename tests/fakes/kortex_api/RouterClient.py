"""Fake: see kortex_api._fake."""

from kortex_api._fake import RouterClient, RouterClientSendOptions  # noqa: F401
