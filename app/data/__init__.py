"""The study data: the SQLite study database (``storage``), the rows the control tick records
(``recording``) and the tidy tables for pandas or R (``export``).

May import ``app.errors`` and ``robot`` only: it knows nothing of sessions, mappings or servers.
"""
