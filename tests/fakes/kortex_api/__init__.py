"""A fake ``kortex_api`` for the tests (see ``_fake``): put ``tests/fakes`` first on the path."""
