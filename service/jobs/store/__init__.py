"""The durable job store, behind one interface (:class:`JobStore`): SQLite embedded (the
default, one machine) or PostgreSQL (any number of service processes and machines)."""

from __future__ import annotations

from pathlib import Path

from service.jobs.store.base import (
    CANCELLED,
    FAILED,
    FINAL,
    INTERRUPTED,
    QUEUED,
    RUNNING,
    SCHEMA_VERSION,
    SUCCEEDED,
    TIMED_OUT,
    DuplicateKey,
    JobRecord,
    JobStore,
    StoreUnavailable,
    runner_name,
)
from service.jobs.store.sqlite import SqliteJobStore

__all__ = [
    "CANCELLED",
    "FAILED",
    "FINAL",
    "INTERRUPTED",
    "QUEUED",
    "RUNNING",
    "SCHEMA_VERSION",
    "SUCCEEDED",
    "TIMED_OUT",
    "DuplicateKey",
    "JobRecord",
    "JobStore",
    "SqliteJobStore",
    "StoreUnavailable",
    "open_store",
    "runner_name",
]


def open_store(url: str | None, path: Path, pool_size: int = 10, password_file: Path | None = None) -> JobStore:
    """The store ``url`` names, or the SQLite file ``path`` if it is unset: ``postgresql://…``
    (libpq's URL), or ``sqlite:///relative/path`` and ``sqlite:////absolute/path`` (SQLAlchemy's
    spelling). ``password_file``: the PostgreSQL password, read from a file (a secret)."""
    if url is None or url == "":
        return SqliteJobStore(path)
    if url.startswith(("postgresql://", "postgres://")):
        try:
            from service.jobs.store.postgres import PostgresJobStore
        except ImportError:
            raise ValueError(
                "DENSITRACK_JOBS_URL names PostgreSQL, but psycopg is not installed: pip install 'densitrack[postgres]'"
            ) from None
        if password_file is not None:
            from psycopg.conninfo import make_conninfo

            try:
                password = Path(password_file).read_text().strip()
            except OSError as exc:
                raise ValueError(f"cannot read DENSITRACK_JOBS_PASSWORD_FILE {password_file}: {exc}") from None
            url = make_conninfo(url, password=password)
        return PostgresJobStore(url, pool_size)
    if url.startswith("sqlite:///"):
        return SqliteJobStore(Path(url.removeprefix("sqlite:///")))
    raise ValueError(f"DENSITRACK_JOBS_URL must start with postgresql:// or sqlite:///, not {url.split(':')[0]!r}")
