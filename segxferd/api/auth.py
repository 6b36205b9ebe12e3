"""API keys on requests: who may call what.

A request sends ``Authorization: Bearer sgx_<id>_<secret>`` (keys:
:mod:`segxferd.store.keys`, ``segxfer keys create``). Two parts:

- :class:`AuthMiddleware` authenticates before anything reads the body: a request to
  any path but the open ones (:data:`OPEN_PATHS`, the docs' static files) without a
  valid key is answered ``401`` with ``WWW-Authenticate: Bearer``, so an anonymous
  client cannot make the server read an upload.
- :func:`require_scope`, a dependency of every non-health router, authorises: ``GET``
  and ``HEAD`` need ``read``, other methods ``write``, the operations of
  :data:`ADMIN_OPERATIONS` ``admin`` — cancelling a job and deleting a label (with
  every copy propagated from it) undo work anyone may have queued or made; a ``403``
  names the scope needed. It also declares the bearer scheme in the OpenAPI document.

When keys are needed (``SEGXFER_AUTH``): ``keys`` always; ``open`` never; ``auto`` (the
default) once the database has a key — revoked ones count, so revoking every key
never reopens a service — and open until then. An ``auto`` service without keys looks
for one at most once per ``SEGXFER_AUTH_CACHE_SECONDS`` (per process), so the first
``segxfer keys create`` takes effect within that time (at once with 0) and an open
service's requests cost no look-up in between; once it has seen a key it stops looking.

A verified key is trusted for ``SEGXFER_AUTH_CACHE_SECONDS`` (default 5 s) without a
database look-up, so a revocation takes effect within that time. Its last use is
written at most once a minute per key and process (:data:`LAST_USED_RESOLUTION`),
after the response, and a failed write is only logged: a busy database never fails
or slows a request for it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from datetime import datetime, timedelta
from typing import Annotated, Any

import anyio.to_thread
from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from segxferd.api.problems import problem_response
from segxferd.errors import AuthenticationError, DatabaseNotReadyError, ScopeError, ServiceError
from segxferd.settings import Settings
from segxferd.store import keys
from segxferd.store.keys import KeyInfo, Scope
from segxferd.store.models import utcnow

__all__ = [
    "ADMIN_OPERATIONS",
    "LAST_USED_RESOLUTION",
    "OPEN_PATHS",
    "PROTECTED",
    "AuthMiddleware",
    "Authenticator",
    "error_response",
    "header_value",
    "is_open_path",
    "require_scope",
    "required_scope",
]

log = logging.getLogger(__name__)

#: Paths answered without a key: health, the root page, the docs and the schema.
OPEN_PATHS = frozenset(
    {"/", "/healthz", "/readyz", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"}
)
_OPEN_PREFIXES = ("/static-offline-docs/",)

#: (method, route path) of the operations that need the ``admin`` scope.
ADMIN_OPERATIONS = frozenset(
    {("POST", "/v1/jobs/{job_id}/cancel"), ("DELETE", "/v1/labels/{label_id}")}
)

#: Last-use times are written at most this often per key and process.
LAST_USED_RESOLUTION = timedelta(seconds=60)

_CACHE_SIZE = 1024
_STATE_KEY = "api_key"
_OPEN = "open"


def is_open_path(path: str) -> bool:
    """Whether ``path`` (without the root path) is answered without a key."""
    return path in OPEN_PATHS or path.startswith(_OPEN_PREFIXES)


def required_scope(method: str, route_path: str) -> Scope:
    """The scope an operation needs (see the module docstring)."""
    method = method.upper()
    if (method, route_path) in ADMIN_OPERATIONS:
        return Scope.ADMIN
    return Scope.READ if method in ("GET", "HEAD") else Scope.WRITE


class Authenticator:
    """One app's key checks: the ``auto`` mode's latch, the cache of verified keys
    and the last-use writes. Made by :func:`segxferd.api.app.create_app`."""

    def __init__(
        self,
        settings: Settings,
        factory: sessionmaker[Session],
        read_factory: sessionmaker[Session],
    ) -> None:
        self.settings = settings
        self._factory = factory
        self._read = read_factory
        self._seen_keys = settings.auth == "keys"
        # monotonic time until which "no key in the database" is trusted (auto mode)
        self._no_keys_until = 0.0
        # sha256(token) -> (key, monotonic expiry); the hash, not the id, so a wrong
        # secret for a cached id is never a hit.
        self._cache: dict[str, tuple[KeyInfo, float]] = {}
        self._touched: dict[str, float] = {}

    # ------------------------------------------------------------------ start-up

    def start(self) -> bool:
        """Create ``SEGXFER_BOOTSTRAP_KEY`` if the database has no key, then log the
        access mode — a WARNING when the service is open. Returns whether keys are
        required."""
        token = self.settings.bootstrap_key
        if token is not None:
            with self._factory() as session, session.begin():
                row = keys.ensure_bootstrap_key(session, token.get_secret_value())
            if row is not None:
                log.info(
                    "created the bootstrap admin key %s from SEGXFER_BOOTSTRAP_KEY", row.key_id
                )
        required = self._keys_required_now()
        if required:
            log.info("API keys required (SEGXFER_AUTH=%s)", self.settings.auth)
        else:
            log.warning(
                "NO AUTHENTICATION: anyone who can reach this service can read, change and "
                "delete everything (SEGXFER_AUTH=%s, no API key in the database); create "
                "one with `segxfer keys create --scope admin --name NAME` to require keys",
                self.settings.auth,
            )
        return required

    def _keys_required_now(self) -> bool:
        if self.settings.auth == "open":
            return False
        if not self._seen_keys:
            with self._read() as session:
                self._seen_keys = keys.any_keys(session)
        return self._seen_keys or self.settings.auth == "keys"

    # ------------------------------------------------------------------ per request

    async def keys_required(self) -> bool:
        if self.settings.auth == "open":
            return False
        if self._seen_keys:
            return True
        now = time.monotonic()
        if now < self._no_keys_until:
            return False
        try:
            required = await anyio.to_thread.run_sync(self._keys_required_now)
        except SQLAlchemyError as exc:
            raise DatabaseNotReadyError(
                f"cannot check for API keys: database error {type(exc).__name__}"
            ) from exc
        if not required:
            self._no_keys_until = now + self.settings.auth_cache_seconds
        return required

    async def authenticate(self, authorization: str | None) -> KeyInfo:
        """The key of an ``Authorization`` header value, or :class:`AuthenticationError`."""
        if authorization is None:
            raise AuthenticationError(
                "this request needs an API key: send Authorization: Bearer <key> "
                "(a key is made with `segxfer keys create`)"
            )
        scheme, _, token = authorization.partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            raise AuthenticationError(
                "the Authorization header must be 'Bearer <key>'", invalid_token=True
            )
        if keys.parse_token(token) is None:  # before hashing: bounds the work
            raise AuthenticationError(
                "malformed API key: expected sgx_<id>_<secret>", invalid_token=True
            )
        digest = keys.hash_token(token)
        hit = self._cache.get(digest)
        now = time.monotonic()
        if hit is not None and hit[1] > now:
            return hit[0]
        try:
            info = await anyio.to_thread.run_sync(self._verify, token)
        except SQLAlchemyError as exc:
            raise DatabaseNotReadyError(
                f"cannot check the API key: database error {type(exc).__name__}"
            ) from exc
        self._seen_keys = True
        if self.settings.auth_cache_seconds > 0:
            if len(self._cache) >= _CACHE_SIZE:
                self._cache.clear()
            self._cache[digest] = (info, now + self.settings.auth_cache_seconds)
        return info

    def _verify(self, token: str) -> KeyInfo:
        with self._read() as session:
            return keys.verify(session, token)

    def due_for_touch(self, info: KeyInfo) -> bool:
        """Whether this key's last use should be written now (once a minute at most)."""
        now = time.monotonic()
        last = self._touched.get(info.key_id)
        if last is not None and now - last < LAST_USED_RESOLUTION.total_seconds():
            return False
        if last is None and info.last_used_at is not None:
            if _age(info.last_used_at) < LAST_USED_RESOLUTION:
                self._touched[info.key_id] = now
                return False
        if len(self._touched) >= _CACHE_SIZE:
            self._touched.clear()
        self._touched[info.key_id] = now
        return True

    def touch(self, key_id: str) -> None:
        """Write ``key_id``'s last use; a database error is logged, not raised."""
        try:
            with self._factory() as session, session.begin():
                keys.touch(session, key_id)
        except SQLAlchemyError as exc:
            log.warning("could not record the use of API key %s: %s", key_id, type(exc).__name__)


def _age(when: datetime) -> timedelta:
    return utcnow() - when


def header_value(scope: MutableMapping[str, Any], name: bytes) -> str | None:
    for key, value in scope.get("headers") or ():
        if key == name:
            return value.decode("latin-1")
    return None


def _route_path(scope: MutableMapping[str, Any]) -> str:
    path: str = scope["path"]
    root = scope.get("root_path") or ""
    return path[len(root) :] if root and path.startswith(root) else path


Receive = Callable[[], Awaitable[MutableMapping[str, Any]]]
Send = Callable[[MutableMapping[str, Any]], Awaitable[None]]


def error_response(exc: ServiceError, scope: MutableMapping[str, Any]) -> Any:
    """The problem+json answer to ``exc`` for a middleware (outside the handlers)."""
    return problem_response(
        exc.status,
        exc.slug,
        exc.detail,
        scope.get("path"),
        headers=getattr(exc, "headers", None),
        **exc.extensions,
    )


class AuthMiddleware:
    """Answer ``401`` to a request without a valid key (where keys are required) before
    the route reads its body; put the key in the request's state for
    :func:`require_scope`. Uses ``app.state.auth`` (an :class:`Authenticator`)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: MutableMapping[str, Any], receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or is_open_path(_route_path(scope)):
            await self.app(scope, receive, send)
            return
        auth: Authenticator = scope["app"].state.auth
        info: KeyInfo | None = None
        try:
            if await auth.keys_required():
                info = await auth.authenticate(header_value(scope, b"authorization"))
        except ServiceError as exc:
            await error_response(exc, scope)(scope, receive, send)
            return
        scope.setdefault("state", {})[_STATE_KEY] = info if info is not None else _OPEN
        await self.app(scope, receive, send)
        if info is not None and auth.due_for_touch(info):
            await anyio.to_thread.run_sync(auth.touch, info.key_id)


_bearer = HTTPBearer(
    auto_error=False,
    scheme_name="apiKey",
    description=(
        "An API key, `sgx_<id>_<secret>` (`segxfer keys create --scope read|write|admin`). "
        "GET needs scope read, other methods write; cancelling a job and deleting a "
        "label need admin. Not needed while the service runs open (no key created)."
    ),
)


async def require_scope(
    request: Request,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
) -> None:
    """Refuse (``403``) a key whose scope is below what the route needs."""
    state = request.scope.get("state", {}).get(_STATE_KEY)
    if state == _OPEN:
        return
    if not isinstance(state, KeyInfo):  # the middleware did not run: refuse, never open
        raise AuthenticationError("this request needs an API key")
    route = request.scope.get("route")
    needed = required_scope(request.method, getattr(route, "path", ""))
    if not state.scope.allows(needed):
        raise ScopeError(needed.value, state.key_id, state.scope.value)


#: ``include_router`` arguments of every router that needs a key.
PROTECTED: dict[str, Any] = {
    "dependencies": [Depends(require_scope)],
    "responses": {
        401: {"description": "no valid API key (missing, malformed, unknown or revoked)"},
        403: {"description": "the key's scope is too low, or a cross-origin change"},
    },
}
