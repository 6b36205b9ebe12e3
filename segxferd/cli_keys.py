"""``segxfer keys``: API keys on the database of the settings, and ``serve``'s access check.

Like ``segxfer db upgrade`` these work on ``SEGXFER_DATABASE_URL`` (or the SQLite file)
directly, not through a running service:

* ``segxfer keys create --scope write --name NAME`` prints the new key once (only its
  hash is stored);
* ``segxfer keys list`` — id, name, scope, created, last used, revoked;
* ``segxfer keys revoke ID``;
* ``segxfer keys generate`` prints a new well-formed key and stores nothing (for
  ``SEGXFER_BOOTSTRAP_KEY``).

:func:`check_serve_access` is what ``segxfer serve`` runs before it listens.
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from segxferd.errors import ServiceError

if TYPE_CHECKING:  # SQLAlchemy is imported by the verbs that use it, not by the CLI
    from sqlalchemy.orm import Session

__all__ = ["check_serve_access", "is_loopback", "keys_app"]

log = logging.getLogger(__name__)

keys_app = typer.Typer(
    help="API keys (scopes read < write < admin) on SEGXFER_DATABASE_URL.", no_args_is_help=True
)
_err = Console(stderr=True, soft_wrap=True)


@contextmanager
def _session() -> Iterator[Session]:
    """One transaction on the settings' database, migrated first; a service error
    exits 1 with its message."""
    from segxferd.settings import Settings
    from segxferd.store.db import make_engine, make_sessionmaker, upgrade

    engine = make_engine(Settings().database_url)
    try:
        upgrade(engine)
        with make_sessionmaker(engine)() as session, session.begin():
            yield session
    except ServiceError as exc:
        _err.print("[red]error:[/] " + escape(exc.detail), highlight=False)
        raise typer.Exit(1) from exc
    finally:
        engine.dispose()


def _when(value: Any) -> str:
    return "—" if value is None else value.strftime("%Y-%m-%d %H:%M:%S UTC")


@keys_app.command("create")
def create(
    name: Annotated[str, typer.Option("--name", help="What the key is for (1-100 characters).")],
    scope: Annotated[str, typer.Option("--scope", help="read, write or admin.")] = "read",
) -> None:
    """Create a key and print it: the only time it is shown."""
    from segxferd.store.keys import create_key

    with _session() as session:
        row, token = create_key(session, name, scope)
    typer.echo(token)
    _err.print(
        f"key {row.key_id} ({escape(row.name)}, scope {row.scope}) created; it is shown "
        "only now: send it as Authorization: Bearer <key> (SEGXFER_API_KEY for the CLI)",
        highlight=False,
    )


@keys_app.command("list")
def list_cmd() -> None:
    """List every key (revoked ones too); secrets are never shown."""
    from segxferd.store.keys import list_keys

    with _session() as session:
        rows = list_keys(session)
    table = Table(title="API keys")
    for column in ("id", "name", "scope", "created", "last used", "revoked"):
        table.add_column(column, overflow="fold")
    for r in rows:
        table.add_row(
            r.key_id,
            r.name,
            r.scope,
            _when(r.created_at),
            _when(r.last_used_at),
            _when(r.revoked_at),
        )
    Console(width=120).print(table)


@keys_app.command("revoke")
def revoke(
    key_id: Annotated[str, typer.Argument(help="The key's id (`segxfer keys list`).")],
) -> None:
    """Revoke a key: requests with it are refused (within SEGXFER_AUTH_CACHE_SECONDS)."""
    from segxferd.store.keys import revoke_key

    with _session() as session:
        row = revoke_key(session, key_id)
    typer.echo(f"key {row.key_id} ({row.name}) revoked at {_when(row.revoked_at)}")


@keys_app.command("generate")
def generate() -> None:
    """Print a new key without storing it (e.g. for SEGXFER_BOOTSTRAP_KEY)."""
    from segxferd.store.keys import generate_token

    typer.echo(generate_token())


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an interface to listen on) is reachable only from this machine."""
    host = host.strip().strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_serve_access(host: str, insecure_open: bool, settings: Any) -> bool:
    """Before ``segxfer serve`` listens on ``host``: migrate, create the bootstrap key,
    and decide. Returns whether keys are required; raises :class:`typer.Exit` (2)
    where the service would be open to a network (any address but loopback) without
    ``--insecure-open``, or where ``SEGXFER_AUTH=keys`` and no key exists."""
    from segxferd.store import keys
    from segxferd.store.db import make_engine, make_sessionmaker, upgrade

    engine = make_engine(settings.database_url)
    try:
        upgrade(engine)
        with make_sessionmaker(engine)() as session, session.begin():
            if settings.bootstrap_key is not None:
                keys.ensure_bootstrap_key(session, settings.bootstrap_key.get_secret_value())
            have_keys = keys.any_keys(session)
    except ServiceError as exc:
        _refuse(f"SEGXFER_BOOTSTRAP_KEY: {exc.detail}")
    finally:
        engine.dispose()
    if settings.auth == "keys" and not have_keys:
        _refuse(
            "SEGXFER_AUTH=keys but the database has no API key: create one with "
            "`segxfer keys create --scope admin --name NAME`"
        )
    required = settings.auth != "open" and have_keys
    if not required and not is_loopback(host) and not insecure_open:
        why = "SEGXFER_AUTH=open" if settings.auth == "open" else "no API key exists"
        _refuse(
            f"refusing to serve {host} without authentication ({why}): anyone on the "
            "network could change and delete everything. Create a key (`segxfer keys "
            "create --scope admin --name NAME`, or set SEGXFER_BOOTSTRAP_KEY), listen on "
            "127.0.0.1, or pass --insecure-open to serve it open anyway"
        )
    if not required and not is_loopback(host):
        log.warning("--insecure-open: serving %s WITHOUT AUTHENTICATION", host)
    return required


def _refuse(message: str) -> NoReturn:
    _err.print("[red]error:[/] " + escape(message), highlight=False)
    raise typer.Exit(2)
