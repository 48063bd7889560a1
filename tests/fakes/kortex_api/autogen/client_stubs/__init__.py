"""Fake: see kortex_api._fake."""
