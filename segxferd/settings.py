"""Service configuration from the environment (``SEGXFER_*`` variables, pydantic-settings).

One :class:`Settings` object configures the store, the API and the workers, so a
docker-compose file or a shell sets everything the same way::

    SEGXFER_DATABASE_URL=postgresql+psycopg://postgres@db/segxfer
    SEGXFER_DASK_SCHEDULER=tcp://scheduler:8786
"""

from __future__ import annotations

from pydantic import Field

from segxferd.store.settings import StoreSettings

__all__ = ["Settings"]


class Settings(StoreSettings):
    """Everything the service reads from its environment.

        Store: ``SEGXFER_DATA_DIR``, ``SEGXFER_DATABASE_URL`` (see
        :class:`~segxferd.store.settings.StoreSettings`).

        API limits: ``SEGXFER_MAX_UPLOAD_BYTES`` (whole request body, a zip included),
        ``SEGXFER_MAX_FILE_BYTES`` (one mesh file, after unzipping), ``SEGXFER_MAX_FACES``
        (per mesh), ``SEGXFER_MAX_FILES`` (per upload), ``SEGXFER_PAGE_LIMIT`` (largest
        ``limit`` of a paged list), ``SEGXFER_THREADS`` (threads running requests' database
    work; more only contend for the GIL, the database pool is sized to match),
    ``SEGXFER_MAX_EXPORT_GRASPS`` (most grasps of one category export; a larger
    category is answered 413), ``SEGXFER_EXPORT_SYNC_GRASPS`` (a category with more
    grasps is exported by an ``export_category`` job, answered 202), ``SEGXFER_MAX_IMPORT_GRASPS`` (most grasps one import
    file may add), ``SEGXFER_POOL_PRE_PING`` (test each pooled connection before use: survives a
    database restart without one failed request per stale connection, at one more
    round trip per request — about a fifth of a grasp query on Postgres; off by
    default, a dropped connection is replaced when it fails).

        Workers: ``SEGXFER_DASK_SCHEDULER`` (address of a ``dask.distributed`` scheduler;
        empty = local processes), ``SEGXFER_N_JOBS`` (processes for fan-out inside a job,
        -1 = all cores), ``SEGXFER_LEASE_SECONDS``, ``SEGXFER_POLL_SECONDS`` (also how
        often a running job's row is read for a cancel).

        Job limits (each job runs in a child process, :mod:`segxferd.workers.isolation`):
        ``SEGXFER_JOB_TIME_LIMIT`` (seconds of wall time, then the job is killed and
        failed), ``SEGXFER_JOB_MEMORY_LIMIT`` (bytes, ``RLIMIT_DATA`` of the child and of
        each of its fan-out processes), ``SEGXFER_JOB_SHUTDOWN_GRACE`` (seconds a running
        job may still finish after the worker is told to stop; then it is killed and
        given back to the queue).
    """

    max_upload_bytes: int = Field(default=256 * 1024 * 1024, gt=0)
    max_file_bytes: int = Field(default=64 * 1024 * 1024, gt=0)
    max_faces: int = Field(default=200_000, gt=0)
    max_files: int = Field(default=200, gt=0)
    max_export_grasps: int = Field(default=200_000, gt=0)
    export_sync_grasps: int = Field(default=20_000, gt=0)
    max_import_grasps: int = Field(default=50_000, gt=0)
    page_limit: int = Field(default=500, gt=0)
    threads: int = Field(default=2, gt=0)
    pool_pre_ping: bool = False

    dask_scheduler: str = ""
    n_jobs: int = 1
    lease_seconds: float = Field(default=60.0, gt=0)
    poll_seconds: float = Field(default=0.5, gt=0)

    job_time_limit: float = Field(default=3600.0, gt=0, le=7 * 24 * 3600)
    job_memory_limit: int = Field(default=4 * 1024**3, ge=256 * 1024**2, le=2**50)
    job_shutdown_grace: float = Field(default=10.0, ge=0, le=3600)
