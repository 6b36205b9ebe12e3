"""Request dependencies: a database session per request and the settings."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from segxferd.settings import Settings

__all__ = ["SessionDep", "SettingsDep", "get_session", "get_settings"]


def get_session(request: Request) -> Iterator[Session]:
    """A session on the app's database; routes open their own transaction with it."""
    with request.app.state.factory() as session:
        yield session


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


SessionDep = Annotated[Session, Depends(get_session)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
