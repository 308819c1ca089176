"""`reeflift keys create|list|revoke` (the API's keys) and `reeflift db upgrade` (the API's database).

The database is found as `reeflift serve` finds it: `--database-url`, else REEFLIFT_DATABASE_URL, else
`sqlite:///VAR/reeflift.db` with `--var` (./var). `keys create` runs the migrations first (like `serve`), so a
key can be made before the first `serve`; `list` and `revoke` refuse a database that does not exist yet rather
than leave an empty file behind. A revocation holds from the API's next request (it tells the API processes
that share VAR/store, or REEFLIFT_STORAGE_DIR, to forget their cached keys).
"""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import sys
from contextlib import contextmanager
from pathlib import Path


class KeysError(Exception):
    """A problem to report in one line (exit 2)."""


def _where(args: argparse.Namespace) -> tuple[str, Path]:
    """(database URL, storage dir) as `reeflift serve --var VAR` would use them."""
    from reeflift.commands.serve import embedded_env

    env = embedded_env(Path(args.var))
    if args.database_url:
        env["REEFLIFT_DATABASE_URL"] = args.database_url
    return env["REEFLIFT_DATABASE_URL"], Path(env["REEFLIFT_STORAGE_DIR"])


def _shown(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def _sqlite_file(url: str) -> Path | None:
    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:" or u.database.startswith("file:"):
        return None
    return Path(u.database)


def _open(url: str, *, migrate: bool):
    """An engine on a database that has the API's tables. Raises KeysError (nothing created) otherwise."""
    from sqlalchemy import inspect
    from sqlalchemy.exc import SQLAlchemyError

    from services.store.db import make_engine, run_migrations

    path = _sqlite_file(url)
    if path is not None and not path.is_file() and not migrate:
        raise KeysError(f"no database at {path}: run `reeflift serve` (or `reeflift db upgrade`) first, "
                        "or pass --var / --database-url")
    try:
        if migrate:
            run_migrations(url)
        engine = make_engine(url)
        if not inspect(engine).has_table("api_keys"):
            engine.dispose()
            raise KeysError(f"the database {_shown(url)} has no API tables: run `reeflift db upgrade` first")
    except SQLAlchemyError as exc:
        detail = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
        raise KeysError(f"cannot use the database {_shown(url)}: {type(exc).__name__}: {detail}") from None
    return engine


def _keys(fn):
    """Run a `keys` action; a KeysError or a database failure is one line on stderr, exit 2."""

    def run(args: argparse.Namespace) -> int:
        from sqlalchemy.exc import SQLAlchemyError

        try:
            return fn(args)
        except KeysError as exc:
            print(f"reeflift keys: {exc}", file=sys.stderr)
            return 2
        except SQLAlchemyError as exc:
            detail = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
            print(f"reeflift keys: database error: {type(exc).__name__}: {detail}", file=sys.stderr)
            return 2

    return run


@contextmanager
def _session(url: str, migrate: bool):
    """A session on the keys database; the engine is disposed afterwards (a CLI run opens it once)."""
    from services.store.db import make_session_factory

    engine = _open(url, migrate=migrate)
    try:
        with make_session_factory(engine)() as session:
            yield session
    finally:
        engine.dispose()


@_keys
def _keys_create(args: argparse.Namespace) -> int:
    from services.store.keys import create_key

    url, _ = _where(args)
    with _session(url, migrate=True) as session:
        token, row = create_key(session, args.lab, args.role, name=args.name)
        session.commit()
    print(token)
    print(f"key {row.id} ({args.role}) for lab {args.lab!r} in {_shown(url)}; shown once, store it now",
          file=sys.stderr)
    return 0


@_keys
def _keys_list(args: argparse.Namespace) -> int:
    from services.api.schemas import utc_iso
    from services.store.keys import list_keys

    url, _ = _where(args)
    with _session(url, migrate=False) as session:
        rows = [(k, lab) for k, lab in list_keys(session) if args.all or not k.revoked]
    print(f"{'id':>5}  {'lab':<20} {'role':<5} {'prefix':<12} {'state':<8} {'created (UTC)':<20} name")
    for k, lab in rows:
        print(f"{k.id:>5}  {lab[:20]:<20} {k.role:<5} {k.prefix:<12} {'revoked' if k.revoked else 'active':<8} "
              f"{utc_iso(k.created_at)[:19] + 'Z':<20} {k.name or ''}")
    return 0


@_keys
def _keys_revoke(args: argparse.Namespace) -> int:
    from services.store.keys import mark_revocation, revoke_key

    url, storage = _where(args)
    with _session(url, migrate=False) as session:
        row = revoke_key(session, args.key_id)
        if row is None:
            raise KeysError(f"no key {args.key_id} in {_shown(url)} (see `reeflift keys list`)")
        session.commit()
    mark_revocation(storage)
    print(f"key {args.key_id} ({row.prefix}...) revoked", file=sys.stderr)
    return 0


def _db_upgrade(args: argparse.Namespace) -> int:
    from services.settings import Settings
    from services.store.db import run_migrations

    url = args.database_url or Settings().database_url
    run_migrations(url, args.revision)
    print(f"database at {url.split('@')[-1]} upgraded to {args.revision}")
    return 0


def _where_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--var", default="./var", help="the folder `reeflift serve --var` uses (./var)")
    p.add_argument("--database-url", default=None,
                   help="default: REEFLIFT_DATABASE_URL, else sqlite:///VAR/reeflift.db")


def register(subparsers) -> None:
    keys = subparsers.add_parser("keys", help="API keys of the HTTP API (create, list, revoke)")
    ksub = keys.add_subparsers(dest="keys_command", metavar="SUBCOMMAND")
    create = ksub.add_parser("create", help="create an API key (prints it once); creates the lab if needed")
    create.add_argument("--lab", required=True, help="lab name")
    create.add_argument("--role", choices=["read", "write"], default="read")
    create.add_argument("--name", default=None, help="a note to recognise the key by")
    _where_options(create)
    create.set_defaults(func=_keys_create)
    lst = ksub.add_parser("list", help="list the API keys (never the tokens)")
    lst.add_argument("--all", action="store_true", help="revoked keys too")
    _where_options(lst)
    lst.set_defaults(func=_keys_list)
    rev = ksub.add_parser("revoke", help="revoke an API key: refused from the API's next request")
    rev.add_argument("key_id", type=int, help="the key's id (`reeflift keys list`)")
    _where_options(rev)
    rev.set_defaults(func=_keys_revoke)
    keys.set_defaults(func=lambda a: (keys.print_help(), 2)[1])

    db = subparsers.add_parser("db", help="the API's database")
    dsub = db.add_subparsers(dest="db_command", metavar="SUBCOMMAND")
    up = dsub.add_parser("upgrade", help="run the Alembic migrations")
    up.add_argument("revision", nargs="?", default="head")
    up.add_argument("--database-url", default=None, help="default: REEFLIFT_DATABASE_URL")
    up.set_defaults(func=_db_upgrade)
    db.set_defaults(func=lambda a: (db.print_help(), 2)[1])
