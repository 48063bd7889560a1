"""Fake: see kortex_api._fake."""

from kortex_api._fake import ARMSTATE_IDLE, ARMSTATE_IN_FAULT, ARMSTATE_SERVOING_READY  # noqa: F401
