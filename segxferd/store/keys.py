"""API keys: create (the secret is shown once), list, revoke, verify.

A token is ``sgx_<key_id>_<secret>``: ``key_id`` 12 hex digits (public, unique,
indexed: a request's key is found by it), ``secret`` 32 random bytes in URL-safe
base64. Only the SHA-256 of the whole token is stored and compared with
:func:`hmac.compare_digest` (constant time).

Why a plain SHA-256 and not a password hash (bcrypt, argon2): those slow hashes make
guessing a *low-entropy* secret from a leaked hash expensive. A 256-bit random secret
cannot be guessed either way, so a slow hash would only cost CPU on every request
(a denial-of-service lever) and buy nothing.

Scopes are ordered, ``read`` < ``write`` < ``admin``: a key allows its scope and
every lower one. A revoked key keeps its row (``revoked_at``), so it stays listed,
its id is never reused, and a database that ever had a key is never taken for one
that had none (see :mod:`segxferd.api.auth`).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import exists, select, update
from sqlalchemy.orm import Session

from segxferd.errors import ApiKeyError, ApiKeyNotFoundError, AuthenticationError
from segxferd.store.models import ApiKey, aware_or_now

__all__ = [
    "MAX_NAME_LENGTH",
    "MAX_TOKEN_LENGTH",
    "KeyInfo",
    "Scope",
    "any_keys",
    "create_key",
    "ensure_bootstrap_key",
    "generate_token",
    "hash_token",
    "list_keys",
    "parse_token",
    "revoke_key",
    "touch",
    "verify",
]

TOKEN_PREFIX = "sgx"
#: Longest Authorization value looked at (a real token is 60 characters).
MAX_TOKEN_LENGTH = 200
MAX_NAME_LENGTH = 100
_TOKEN = re.compile(r"sgx_([0-9a-f]{12})_([A-Za-z0-9_-]{43})")
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")
# Compared against when no key has the id, so an unknown id costs the same time.
_DUMMY_HASH = hashlib.sha256(b"no such key").hexdigest()


class Scope(enum.StrEnum):
    """What a key may do: ``read`` < ``write`` < ``admin``."""

    READ = "read"
    WRITE = "write"
    ADMIN = "admin"

    @property
    def rank(self) -> int:
        return list(Scope).index(self)

    def allows(self, needed: Scope) -> bool:
        """Whether a key of this scope may do what needs ``needed``."""
        return self.rank >= needed.rank


@dataclass(frozen=True)
class KeyInfo:
    """A verified key, as the API keeps it (no secret, no hash)."""

    key_id: str
    name: str
    scope: Scope
    last_used_at: datetime | None


def generate_token() -> str:
    """A new token ``sgx_<12 hex>_<43 base64url>`` (stores nothing)."""
    return f"{TOKEN_PREFIX}_{secrets.token_hex(6)}_{secrets.token_urlsafe(32)}"


def parse_token(token: str) -> str | None:
    """The ``key_id`` of a well-formed token, else None."""
    if len(token) > MAX_TOKEN_LENGTH:
        return None
    m = _TOKEN.fullmatch(token)
    return m.group(1) if m else None


def hash_token(token: str) -> str:
    """The stored form of a token: SHA-256, hex (see the module docstring for why)."""
    return hashlib.sha256(token.encode("ascii")).hexdigest()


def _scope(scope: str | Scope) -> Scope:
    try:
        return Scope(scope)
    except ValueError:
        raise ApiKeyError(
            f"scope: {scope!r} is not one of {', '.join(s.value for s in Scope)}"
        ) from None


def _name(name: str) -> str:
    name = name.strip()
    if not name or len(name) > MAX_NAME_LENGTH or _CONTROL.search(name):
        raise ApiKeyError(
            f"name: must be 1 to {MAX_NAME_LENGTH} characters without control characters"
        )
    return name


def create_key(
    session: Session, name: str, scope: str | Scope, token: str | None = None
) -> tuple[ApiKey, str]:
    """Add a key; returns the row and the token — the only time the token exists.

    ``token`` (default: :func:`generate_token`) must be well-formed; a bootstrap key
    from the environment is passed here.
    """
    token = generate_token() if token is None else token
    key_id = parse_token(token)
    if key_id is None:
        raise ApiKeyError(
            "token: not of the form sgx_<12 hex digits>_<43 URL-safe base64 characters> "
            "(make one with `segxfer keys generate`)"
        )
    if session.scalar(select(exists().where(ApiKey.key_id == key_id))):
        raise ApiKeyError(f"token: a key with id {key_id} exists already")
    row = ApiKey(key_id=key_id, name=_name(name), scope=_scope(scope).value)
    row.secret_hash = hash_token(token)
    session.add(row)
    session.flush()
    return row, token


def list_keys(session: Session) -> list[ApiKey]:
    """Every key, revoked ones included, oldest first."""
    return list(session.scalars(select(ApiKey).order_by(ApiKey.id)))


def _get(session: Session, key_id: str) -> ApiKey:
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
    if row is None:
        raise ApiKeyNotFoundError(key_id)
    return row


def revoke_key(session: Session, key_id: str, now: datetime | None = None) -> ApiKey:
    """Revoke the key ``key_id`` (the public id :func:`list_keys` shows); revoking a
    revoked key keeps its first revocation time."""
    row = _get(session, key_id)
    if row.revoked_at is None:
        row.revoked_at = aware_or_now(now)
        session.flush()
    return row


def any_keys(session: Session) -> bool:
    """Whether the database has ever had a key (revoked ones count)."""
    return bool(session.scalar(select(exists().where(ApiKey.id.is_not(None)))))


def verify(session: Session, token: str) -> KeyInfo:
    """The key ``token`` is; :class:`AuthenticationError` if it is malformed, unknown,
    wrong or revoked."""
    key_id = parse_token(token)
    if key_id is None:
        raise AuthenticationError(
            "malformed API key: expected Authorization: Bearer sgx_<id>_<secret>",
            invalid_token=True,
        )
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
    stored = row.secret_hash if row is not None else _DUMMY_HASH
    if not hmac.compare_digest(stored, hash_token(token)) or row is None:
        raise AuthenticationError("invalid API key", invalid_token=True)
    if row.revoked_at is not None:
        raise AuthenticationError(f"API key {key_id} was revoked", invalid_token=True)
    return KeyInfo(row.key_id, row.name, Scope(row.scope), row.last_used_at)


def touch(session: Session, key_id: str, now: datetime | None = None) -> None:
    """Record that ``key_id`` was used at ``now`` (one UPDATE)."""
    session.execute(
        update(ApiKey).where(ApiKey.key_id == key_id).values(last_used_at=aware_or_now(now))
    )


def ensure_bootstrap_key(session: Session, token: str) -> ApiKey | None:
    """Create the admin key ``token`` named ``bootstrap`` if the database has no key
    yet; returns it, or None when keys exist (the token is then ignored)."""
    if any_keys(session):
        return None
    row, _ = create_key(session, "bootstrap", Scope.ADMIN, token=token)
    return row
