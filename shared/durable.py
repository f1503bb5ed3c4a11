"""Crash-safe local state: an sqlite database whose every transaction is durable.

WAL journal + synchronous=FULL: a committed transaction survives a crash or a power cut, and a
process killed mid-write leaves the old or the new state, never a torn one. Used by the space
link's outbox and the ground station's ledger (exactly-once delivery across restarts).
"""
from __future__ import annotations

import sqlite3


def open_durable(path: str, *schema: str) -> sqlite3.Connection:
    """Connect (autocommit; callers group writes in explicit transactions) and create `schema`."""
    db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    for statement in schema:
        db.execute(statement)
    return db
