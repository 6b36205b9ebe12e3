"""The service's errors: one base, :class:`ServiceError`, that knows how it is answered.

Each class carries the HTTP ``status`` and the ``slug`` of the RFC 9457 problem
``type`` it is answered with (``https://segxfer.dev/problems/<slug>``); an instance
carries the ``detail`` (naming the field or row and the reason) and the extension
members of the body. The API registers one handler for the base
(:mod:`segxferd.api.problems`), so a store function or a route raises the typed error
and never formats a response.

Only these classes become 4xx answers. A built-in exception (``KeyError``,
``ValueError``, ``LookupError`` ...) reaching the API is a bug and is answered ``500``:
that is why none of these classes derives from one, and why the library's and the
database's errors are converted where their meaning is known (see the routes).

The module sits at the bottom of the service: the store, the API and the workers
import it; it imports nothing of theirs.
"""

from __future__ import annotations

from typing import Any, ClassVar

__all__ = [
    "ApiKeyError",
    "ApiKeyNotFoundError",
    "AuthenticationError",
    "BackupError",
    "BackupToolMissingError",
    "CategoryExistsError",
    "CategoryNotFoundError",
    "CategoryNotReadyError",
    "CategoryParamsError",
    "ClusterNotFoundError",
    "Conflict",
    "CrossOriginError",
    "CursorError",
    "DatabaseNotReadyError",
    "EmptyUploadError",
    "ExportNotReadyError",
    "ExportTooLargeError",
    "Forbidden",
    "GraspInputError",
    "GraspNotFoundError",
    "ImportFormatError",
    "Invalid",
    "InvalidArchiveError",
    "InvalidFileNameError",
    "InvalidMeshError",
    "JobFinishedError",
    "JobNotFoundError",
    "LabelError",
    "LabelNotFoundError",
    "MeshNotFoundError",
    "NotAnExportError",
    "NotFound",
    "NotSegmentedError",
    "ParserUnavailableError",
    "PropagatedLabelError",
    "ReferenceMismatchError",
    "ReferenceNotFoundError",
    "RestoreRefusedError",
    "ScopeError",
    "ServiceError",
    "TooLargeError",
    "TooManyFacesError",
    "TooManyFilesError",
    "TransferredGraspError",
    "Unauthorized",
    "Unavailable",
    "UnsafeArchiveError",
    "UnsupportedFileTypeError",
    "UploadSizeError",
]


class ServiceError(Exception):
    """An error answered as a problem: ``status`` and ``slug`` come from the class,
    ``detail`` (the message) and ``extensions`` (extra body members) from the instance."""

    status: ClassVar[int] = 500
    slug: ClassVar[str] = "internal"

    def __init_subclass__(cls, *, status: int = 0, slug: str = "", **kwargs: Any) -> None:
        """``class TooLargeError(Invalid, status=413, slug="too-large")``: a subclass
        names what differs from its parent."""
        super().__init_subclass__(**kwargs)
        cls.status = status or cls.status
        cls.slug = slug or cls.slug

    def __init__(self, detail: str, **extensions: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extensions = extensions


# --------------------------------------------------------------------------- families


class NotFound(ServiceError, status=404, slug="not-found"):
    """Something the request names does not exist (404)."""


class Conflict(ServiceError, status=409, slug="conflict"):
    """The request conflicts with the stored state (409): retry after it changes."""


class Invalid(ServiceError, status=422, slug="invalid"):
    """The request itself is wrong (422 unless a subclass says otherwise)."""


class Unavailable(ServiceError, status=503, slug="unavailable"):
    """The service cannot answer now (503): retry later."""


# --------------------------------------------------------------------------- 404


class _RowNotFound(NotFound):
    """No ``noun`` row has the given id: ``"mesh 7 not found"``; ``<noun>_id`` holds it."""

    noun: ClassVar[str]

    def __init_subclass__(cls, *, noun: str = "", **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.noun = noun or getattr(cls, "noun", "")
        if not cls.noun:
            raise TypeError(f"{cls.__name__}: noun must name the missing row, got none")

    def __init__(self, row_id: int) -> None:
        setattr(self, f"{self.noun}_id", row_id)
        super().__init__(f"{self.noun} {row_id} not found")


class CategoryNotFoundError(_RowNotFound, noun="category"):
    category_id: int


class MeshNotFoundError(_RowNotFound, noun="mesh"):
    mesh_id: int


class GraspNotFoundError(_RowNotFound, noun="grasp"):
    grasp_id: int


class ClusterNotFoundError(_RowNotFound, noun="cluster"):
    cluster_id: int


class LabelNotFoundError(_RowNotFound, noun="label"):
    label_id: int


class JobNotFoundError(_RowNotFound, noun="job"):
    job_id: int


class ReferenceNotFoundError(NotFound):
    """A category has no segmentation with stored candidates to segment against."""

    def __init__(self, category_id: int, exclude_mesh_id: int | None = None) -> None:
        self.category_id = category_id
        self.exclude_mesh_id = exclude_mesh_id
        but = "" if exclude_mesh_id is None else f" other than mesh {exclude_mesh_id}'s"
        super().__init__(
            f"category {category_id} has no segmentation with stored candidates{but}: "
            "run its segment_category job first"
        )


# --------------------------------------------------------------------------- 409


class CategoryExistsError(Conflict):
    """A category with that name exists; the body's ``field`` is ``"name"``."""

    def __init__(self, name: str) -> None:
        self.name = name
        super().__init__(f"a category named {name!r} already exists", field="name")


class CategoryNotReadyError(Conflict, slug="not-ready"):
    """The category is not ``ready`` (segmented and clustered) for what was asked.

    ``category_status`` is its status; a job that meets one while the category is
    ``pending`` or ``processing`` is retried later (``retryable``), one on a ``failed``
    category fails for good.
    """

    def __init__(self, detail: str, category_status: str, **extensions: Any) -> None:
        self.category_status = category_status
        super().__init__(detail, **extensions)

    @property
    def retryable(self) -> bool:
        """Whether waiting can help: the category's segmentation has not failed."""
        return self.category_status != "failed"


class ReferenceMismatchError(Conflict, slug="reference-mismatch"):
    """A category's stored segmentations disagree on ``eta_r``/``sigma_d`` (or lack them)."""


class NotSegmentedError(Conflict, slug="not-segmented"):
    """The mesh has no segmentation yet (its category's job has not written one)."""

    def __init__(self, mesh_id: int) -> None:
        self.mesh_id = mesh_id
        super().__init__(f"mesh {mesh_id} is not segmented yet (see its category's jobs)")


class JobFinishedError(Conflict, slug="job-finished"):
    """A job that already finished cannot be cancelled."""

    def __init__(self, job_id: int, status: str) -> None:
        self.job_id = job_id
        super().__init__(f"job {job_id} already {status}; nothing to cancel")


class PropagatedLabelError(Conflict, slug="propagated-label"):
    """A propagated label copy cannot be removed by itself: remove its origin."""

    def __init__(self, label_id: int, origin_label_id: int) -> None:
        self.label_id = label_id
        self.origin_label_id = origin_label_id
        super().__init__(
            f"label {label_id} was propagated from label {origin_label_id}; "
            f"remove label {origin_label_id} instead"
        )


# --------------------------------------------------------------------------- 4xx input


class CursorError(Invalid, slug="invalid-cursor"):
    """A pagination cursor that this service did not produce (or for another list);
    the body's ``field`` is ``"cursor"``."""

    def __init__(self, detail: str) -> None:
        super().__init__(detail, field="cursor")


class CategoryParamsError(Invalid, slug="invalid-params"):
    """A category parameter is invalid; ``field`` names it (``"transfer.repair"``).

    A job that meets one fails for good (retrying cannot fix the category's params).
    The body's ``field`` member is the request's path to it, ``"params.transfer.repair"``.
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"params.{field}: {reason}", field=f"params.{field}")


class GraspInputError(Invalid, slug="invalid-grasp"):
    """A grasp spec is invalid; the body names ``index``, ``field`` and ``reason``.

    Attributes
    ----------
    index : int or None
        Which grasp of a batch (None for a single spec).
    field : str
        The offending field of the spec: ``"axis"``, ``"center"``, ``"width"``,
        ``"contacts[0].point"``, ``"contacts[1].barycentric"``, ``"c1"`` (jaw 1 of a
        center/axis grasp) …
    reason : str
        What is wrong, in words a user can act on.
    """

    def __init__(self, field: str, reason: str, index: int | None = None) -> None:
        self.index = index
        self.field = field
        self.reason = reason
        where = field if index is None else f"grasps[{index}].{field}"
        super().__init__(f"{where}: {reason}", index=index, field=field, reason=reason)

    def at(self, index: int) -> GraspInputError:
        """The same error for grasp ``index`` of a batch."""
        return GraspInputError(self.field, self.reason, index)


class LabelError(Invalid, slug="invalid-label"):
    """A label request that cannot be carried out (a bad name, kind or target); the
    message says why."""


class TransferredGraspError(Invalid, slug="transferred-grasp"):
    """Only an original grasp is (re-)transferred, not one transferred from it."""

    def __init__(self, grasp_id: int, parent_id: int, root_id: int) -> None:
        self.grasp_id = grasp_id
        super().__init__(
            f"grasp {grasp_id} was itself transferred from grasp {parent_id}; "
            f"transfer its original, grasp {root_id}"
        )


# --------------------------------------------------------------------------- uploads
# The detail names the file (a zip member as ``archive.zip/member``) and the limit;
# the body's ``file`` member names the file where there is one.


class InvalidMeshError(Invalid, slug="invalid-mesh"):
    """A file that is not a valid mesh (from :class:`segxfer.errors.MeshError`)."""


class InvalidArchiveError(Invalid, slug="invalid-archive"):
    """A zip that cannot be read or unpacked."""


class UploadSizeError(Invalid, slug="invalid-upload-size"):
    """An upload's ``physical_size``, ``scale`` or ``units`` form field is invalid or
    conflicts with the category's; ``field`` names the form field.

    The body's ``field`` member is that name (``"units"``).
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}", field=field)


class EmptyUploadError(Invalid, slug="empty-upload"):
    """An upload with no mesh file in it."""


class UnsafeArchiveError(Invalid, status=400, slug="unsafe-archive"):
    """A zip member whose path could leave the archive (absolute, ``..``, non-POSIX)."""


class TooLargeError(Invalid, status=413, slug="too-large"):
    """A file (or the request body) over its byte limit."""


class TooManyFilesError(Invalid, status=413, slug="too-many-files"):
    """More mesh files in one upload than ``SEGXFER_MAX_FILES``."""


class TooManyFacesError(Invalid, status=413, slug="too-many-faces"):
    """A mesh with more faces than ``SEGXFER_MAX_FACES``."""


class UnsupportedFileTypeError(Invalid, status=415, slug="unsupported-file-type"):
    """A file that is neither a supported mesh format nor a zip."""


# --------------------------------------------------------------------------- exports


class ExportTooLargeError(Invalid, status=413, slug="export-too-large"):
    """A category with more grasps than one export may hold (``SEGXFER_MAX_EXPORT_GRASPS``)."""

    def __init__(self, category_id: int, n_grasps: int, limit: int) -> None:
        self.category_id = category_id
        super().__init__(
            f"category {category_id} has {n_grasps} grasps; an export holds at most {limit} "
            "(SEGXFER_MAX_EXPORT_GRASPS)",
            n_grasps=n_grasps,
            limit=limit,
        )


class NotAnExportError(NotFound, slug="not-an-export"):
    """A job id that names no ``export_category`` job."""

    def __init__(self, job_id: int, kind: str) -> None:
        self.job_id = job_id
        super().__init__(f"job {job_id} is a {kind} job, not an export_category job")


class ExportNotReadyError(Conflict, slug="export-not-ready"):
    """An export job that has not succeeded (yet): poll ``GET /v1/jobs/{id}``."""

    def __init__(self, job_id: int, status: str) -> None:
        self.job_id = job_id
        super().__init__(
            f"export job {job_id} is {status}; its file is served once it has succeeded",
            job_status=status,
        )


class ImportFormatError(Invalid, slug="invalid-import"):
    """An import file that cannot be imported; ``field`` names where (``"line 3.kind"``,
    ``"grasps/transforms"``), ``reason`` what is wrong."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}", field=field, reason=reason)


# --------------------------------------------------------------------------- 503


class DatabaseNotReadyError(Unavailable, slug="not-ready"):
    """The database is unreachable or its schema is not at the migrations' head."""


class SegmentationQueuedError(Conflict, slug="segmentation-queued"):
    """The category's segmentation is already queued or running: follow that job."""

    def __init__(self, category_id: int, job_id: int) -> None:
        self.category_id = category_id
        self.job_id = job_id
        super().__init__(
            f"category {category_id}'s segmentation is already queued or running "
            f"(job {job_id}); follow it with GET /v1/jobs/{job_id}",
            job_id=job_id,
        )


class NothingToProcessError(Conflict, slug="nothing-to-process"):
    """The category has nothing a segmentation would change: no meshes, or it is
    ``ready`` and re-segmenting was not asked for (``force``)."""


# --------------------------------------------------------------------------- backups
# Raised by ``segxfer backup`` / ``segxfer restore`` (store/backup.py), never by a route.


class BackupError(Invalid, slug="invalid-backup"):
    """A backup archive that cannot be written or read back: the detail names the
    archive (and its member) and the reason."""


class BackupToolMissingError(BackupError, slug="backup-tool-missing"):
    """A Postgres backup or restore needs ``pg_dump``/``pg_restore``/``psql`` and one
    is not installed; ``tool`` names it."""

    def __init__(self, tool: str) -> None:
        self.tool = tool
        super().__init__(
            f"{tool} not found on PATH (install the PostgreSQL client tools, e.g. the "
            "Debian package postgresql-client, matching the server's major version)",
            tool=tool,
        )


class RestoreRefusedError(Conflict, slug="restore-refused"):
    """A restore that would lose data or cannot be applied: a non-empty target without
    ``--force``, an archive from a newer schema revision or of another backend."""


# --------------------------------------------------------------------------- access
# API keys (segxferd.store.keys) and the checks of segxferd.api.auth / api.origins.


class Unauthorized(ServiceError, status=401, slug="unauthorized"):
    """The request carries no valid credentials (401)."""


class Forbidden(ServiceError, status=403, slug="forbidden"):
    """The request is refused whoever sends it, or for the key that sent it (403)."""


class AuthenticationError(Unauthorized):
    """A request without a valid API key: none sent, malformed, unknown or revoked.

    ``headers`` is the ``WWW-Authenticate`` challenge (RFC 6750) the answer carries.
    """

    def __init__(self, detail: str, *, invalid_token: bool = False) -> None:
        super().__init__(detail)
        challenge = 'Bearer realm="segxfer"'
        if invalid_token:
            challenge += ', error="invalid_token"'
        self.headers = {"WWW-Authenticate": challenge}


class ScopeError(Forbidden, slug="insufficient-scope"):
    """A valid key whose scope is below what the request needs."""

    def __init__(self, needed: str, key_id: str, scope: str) -> None:
        self.needed = needed
        super().__init__(
            f"this request needs scope {needed!r}; key {key_id} has scope {scope!r}",
            needed_scope=needed,
            scope=scope,
        )


class CrossOriginError(Forbidden, slug="cross-origin"):
    """An unsafe request (POST, PUT, PATCH, DELETE) from a browser page of another origin."""

    def __init__(self, origin: str) -> None:
        super().__init__(
            f"Origin {origin!r} is neither this service's origin nor in "
            "SEGXFER_ALLOWED_ORIGINS; cross-origin changes are refused",
            origin=origin,
        )


class ApiKeyError(Invalid, slug="invalid-api-key"):
    """An API key argument that cannot be used (a bad scope, name or token format)."""


class ApiKeyNotFoundError(NotFound, slug="api-key-not-found"):
    """No API key has that id."""

    def __init__(self, key: str) -> None:
        self.key = key
        super().__init__(f"no API key {key!r}")


class InvalidFileNameError(Invalid, slug="invalid-file-name"):
    """An uploaded file's name (a zip member's ``archive.zip/member`` included) is over
    the 255 characters of ``meshes.name`` or holds a control character; ``file`` names it."""


class ParserUnavailableError(Unavailable, slug="parser-unavailable"):
    """The processes that parse uploaded meshes cannot be started (503: retry)."""
