"""HTTP API v1: FastAPI routers (:mod:`segxferd.api.routes`), pydantic bodies
(:mod:`segxferd.api.schemas`, importable without FastAPI: the client uses them),
problem+json errors and the app factory :func:`segxferd.api.app.create_app`.

Deliberately imports nothing, so ``import segxferd.api.schemas`` stays light.
"""
