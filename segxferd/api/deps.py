"""Request dependencies: the session factory and the settings.

Routes open their database session themselves, inside the route::

    def get(mesh_id: int, db: SessionFactoryDep) -> MeshOut:
        with db() as session:
            ...

A sync route always runs to its end in its worker thread, so its ``with`` block
returns the connection to the pool even when the client went away mid-request. (A
``yield`` dependency's teardown is skipped when the request is cancelled, which leaked
a pooled connection per dropped request; it also cost two thread-pool round trips.)
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session, sessionmaker

from segxferd.api.parse_pool import ParsePool
from segxferd.settings import Settings

__all__ = [
    "ParsePoolDep",
    "ReadSessionFactoryDep",
    "SessionFactoryDep",
    "SettingsDep",
    "get_read_session_factory",
    "get_session_factory",
    "get_settings",
]


async def get_session_factory(request: Request) -> sessionmaker[Session]:
    """The app's session factory (no I/O, so no thread-pool hop)."""
    return request.app.state.factory


async def get_read_session_factory(request: Request) -> sessionmaker[Session]:
    """A session factory for routes that only read one consistent statement (no
    transaction on Postgres; see :func:`segxferd.api.app.create_app`)."""
    return request.app.state.read_factory


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


SessionFactoryDep = Annotated[sessionmaker[Session], Depends(get_session_factory)]
ReadSessionFactoryDep = Annotated[sessionmaker[Session], Depends(get_read_session_factory)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


async def get_parse_pool(request: Request) -> ParsePool:
    """The app's pool of mesh-parser processes (:mod:`segxferd.api.parse_pool`)."""
    return request.app.state.parse_pool


ParsePoolDep = Annotated[ParsePool, Depends(get_parse_pool)]
