"""segxferd: the segxfer service, layered on the pure :mod:`segxfer` library.

Layers (each may import only the ones below it):

- :mod:`segxferd.api` (later): HTTP routers and schemas; writes rows and enqueues jobs.
- :mod:`segxferd.workers` (later): the job loop and one handler per job kind.
- :mod:`segxferd.store`: persistence — SQLAlchemy models, engine/sessions, array blobs.
- :mod:`segxferd.migrations`: the Alembic environment that owns every table.

:mod:`segxfer`, the geometry library, imports none of these.
"""
