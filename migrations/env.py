"""Alembic environment. The URL, first found wins: `config.attributes["url"]` (programmatic),
`-x url=...`, `sqlalchemy.url` in alembic.ini, `REEFLIFT_DATABASE_URL` (services.settings.Settings)."""
from __future__ import annotations

from alembic import context
from sqlalchemy.engine import make_url

from services.store.db import make_engine
from services.store.models import Base

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    url = config.attributes.get("url") or context.get_x_argument(as_dictionary=True).get("url")
    url = url or config.get_main_option("sqlalchemy.url")
    if not url:
        from services.settings import Settings

        url = Settings().database_url
    return url


def run_migrations_offline() -> None:
    url = _url()
    context.configure(url=url, target_metadata=target_metadata, literal_binds=True,
                      render_as_batch=make_url(url).get_backend_name() == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    url = _url()
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            if connection.dialect.name == "sqlite":
                # SQLite rebuilds tables to alter them (batch "recreate"): with foreign keys on, dropping the old
                # parent table would run its children's ON DELETE CASCADE. Off for this connection only (the
                # pragma is a no-op inside a transaction, hence before the migrations' transaction begins).
                connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
                connection.commit()
            context.configure(connection=connection, target_metadata=target_metadata,
                              render_as_batch=connection.dialect.name == "sqlite")
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
