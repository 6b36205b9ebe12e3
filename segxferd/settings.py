"""Service configuration from the environment (``SEGXFER_*`` variables, pydantic-settings).

One :class:`Settings` object configures the store, the API and the workers, so a
docker-compose file or a shell sets everything the same way::

    SEGXFER_DATABASE_URL=postgresql+psycopg://postgres@db/segxfer
    SEGXFER_DASK_SCHEDULER=tcp://scheduler:8786
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import NoDecode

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
    default, a dropped connection is replaced when it fails), ``SEGXFER_GC_FREEZE``
    (after start-up, move the objects alive to the garbage collector's permanent
    generation so a full collection does not walk them: an 80-100 ms stall of every
    request otherwise; default on).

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

        Access (:mod:`segxferd.api.auth`): ``SEGXFER_AUTH`` (``auto``: API keys required
        once the database has one, open until then; ``keys``: always required;
        ``open``: never checked), ``SEGXFER_ALLOWED_ORIGINS`` (comma-separated origins,
        besides the service's own, whose browser pages may POST/DELETE),
        ``SEGXFER_BOOTSTRAP_KEY`` (an ``sgx_…`` token created as an admin key on start
        when the database has no key), ``SEGXFER_AUTH_CACHE_SECONDS`` (how long a
        verified key is trusted without a database look-up: a revocation takes effect
        within it; and how long an ``auto`` service without keys trusts that answer: the
        first key takes effect within it).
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
    gc_freeze: bool = True

    dask_scheduler: str = ""
    n_jobs: int = 1
    lease_seconds: float = Field(default=60.0, gt=0)
    poll_seconds: float = Field(default=0.5, gt=0)

    job_time_limit: float = Field(default=3600.0, gt=0, le=7 * 24 * 3600)
    job_memory_limit: int = Field(default=4 * 1024**3, ge=256 * 1024**2, le=2**50)
    job_shutdown_grace: float = Field(default=10.0, ge=0, le=3600)

    auth: Literal["auto", "keys", "open"] = "auto"
    allowed_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    bootstrap_key: SecretStr | None = None
    auth_cache_seconds: float = Field(default=5.0, ge=0, le=300)

    @field_validator("bootstrap_key", mode="before")
    @classmethod
    def _unset_if_empty(cls, value: object) -> object:
        """An empty ``SEGXFER_BOOTSTRAP_KEY`` (docker-compose's default) is no key."""
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("allowed_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        """``"https://a.org, http://b:8000"`` → each origin, trailing ``/`` removed."""
        if isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        if isinstance(value, list):
            return [str(v).strip().rstrip("/").lower() for v in value]
        return value

    # HTTP (segxferd/api/server.py, segxferd/api/http_limits.py): ``Retry-After`` of a
    # 503; a request head must be complete within header_timeout_seconds (else the
    # connection is closed) and at most max_header_bytes (else 431); a body that sends
    # nothing for body_timeout_seconds is 408; idle keep-alive connections close after
    # keep_alive_seconds; uvicorn holds at most max_connections (a plain 503 past it);
    # at most max_concurrent_requests data requests run at once (503 problem past it;
    # /healthz and /readyz are never counted).
    retry_after_seconds: int = Field(default=5, gt=0, le=3600)
    header_timeout_seconds: float = Field(default=10.0, gt=0, le=600)
    max_header_bytes: int = Field(default=64 * 1024, ge=1024, le=1024 * 1024)
    body_timeout_seconds: float = Field(default=30.0, gt=0, le=3600)
    keep_alive_seconds: int = Field(default=5, gt=0, le=600)
    max_connections: int = Field(default=512, gt=0)
    max_concurrent_requests: int = Field(default=64, gt=0)
    # Bounded inputs (issue 14): SEGXFER_MAX_JSON_BYTES caps every request body that is
    # not a multipart upload (SEGXFER_MAX_UPLOAD_BYTES caps those);
    # SEGXFER_MAX_UNZIPPED_BYTES the mesh bytes of one upload after unzipping, and
    # SEGXFER_MAX_ZIP_RATIO a zip member's unpacked size over its packed size (both
    # checked while inflating, before a byte past them is held); SEGXFER_PARSE_PROCESSES
    # the processes parsing uploaded meshes, each parse bounded by
    # SEGXFER_PARSE_SECONDS (CPU) and SEGXFER_PARSE_MEMORY_BYTES (address space).
    max_json_bytes: int = Field(default=1024 * 1024, gt=0)
    max_unzipped_bytes: int = Field(default=512 * 1024 * 1024, gt=0)
    max_zip_ratio: float = Field(default=100.0, gt=1)
    parse_processes: int = Field(default=1, gt=0)
    parse_seconds: float = Field(default=60.0, gt=0)
    parse_memory_bytes: int = Field(default=4 * 1024**3, gt=0)
