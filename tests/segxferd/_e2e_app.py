"""The app the end-to-end tests serve: the API alone, without its in-process worker.

:func:`segxferd.service.create_service` runs an in-process worker by default on SQLite
and reads no environment switch to turn it off, so ``tests/segxferd/test_e2e.py`` serves
this factory (``uvicorn _e2e_app:app --factory --app-dir tests/segxferd``) and runs its worker as a
separate process.
"""

from __future__ import annotations

from fastapi import FastAPI

from segxferd.service import create_service

__all__ = ["app"]


def app() -> FastAPI:
    """The service from ``SEGXFER_*`` settings, with no worker thread."""
    return create_service(worker=False)
