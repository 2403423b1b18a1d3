"""Versioned per-robot adapters: SQLAlchemy store (SQLite by default, PostgreSQL at scale),
content-addressed artifact store, aliases with history, adaptation jobs with leases.

Self-contained: imports no other package of this project."""
