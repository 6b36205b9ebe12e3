"""A typed, synchronous Python client for the segxfer HTTP API v1.

It needs only :mod:`httpx` and :mod:`pydantic`: answers are the API's own response
models (:mod:`segxferd.api.schemas`, plain pydantic), and every error the service
answers — RFC 9457 ``application/problem+json`` — is raised as an :class:`ApiError`
(:class:`NotFound` for 404, :class:`Conflict` for 409)::

    from segxferd.client import Client

    with Client("http://127.0.0.1:8000") as api:
        mugs = api.create_category("mugs")
        up = api.upload(mugs.id, ["mug_01.off", "mug_02.off"])
        api.wait(up.jobs[0])                       # segmentation and clustering
        mesh = up.meshes[0].id
        added = api.add_grasps(mesh, [{"center": [0, 0, 0.05], "axis": [1, 0, 0]}],
                               labels=["pour"])
        api.wait(added.job)                        # propagation to the other mugs
        for g in api.iter_grasps(mesh_id=mesh, label="pour", min_robustness=0.5):
            print(g.id, g.robustness, g.center)

Lengths are metres. Long work answers with a :class:`~segxferd.api.schemas.JobOut`;
:meth:`Client.wait` polls it to its end.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel

from segxferd.api.export_schemas import CategoryImported, GraspsImported
from segxferd.api.schemas import (
    CategoryOut,
    ClusterOut,
    GraspDetail,
    GraspOut,
    GraspsCreated,
    JobOut,
    LabelCreated,
    LabelOut,
    MeshOut,
    Page,
    SegmentationOut,
    SegmentOut,
    TransferOut,
    UploadOut,
)

__all__ = [
    "DEFAULT_URL",
    "STAGES",
    "ApiError",
    "Client",
    "Conflict",
    "JobFailed",
    "NotFound",
    "StageFailed",
]

#: Where :class:`Client` connects when neither ``base_url`` nor ``SEGXFER_URL`` is given.
DEFAULT_URL = "http://127.0.0.1:8000"

#: Job states after which a job never changes again.
FINAL_STATES = frozenset({"succeeded", "failed", "cancelled"})

#: A category's processing stages, in order (``CategoryOut.stages``).
STAGES = ("segmented", "clustered", "aligned")

M = TypeVar("M", bound=BaseModel)

FileSpec = str | os.PathLike[str] | tuple[str, bytes]


class ApiError(Exception):
    """An error answer of the API (4xx/5xx), from its problem+json body.

    Attributes
    ----------
    status : int
        HTTP status code.
    type : str
        The problem type URI (``https://segxfer.dev/problems/<slug>``; ``about:blank``
        when the body was not problem+json).
    title, detail : str
        The status phrase and the human explanation.
    body : dict
        The whole problem body, extension members included (``errors`` of a
        validation problem, ``file`` of a rejected upload, ...).
    """

    def __init__(self, status: int, type: str, title: str, detail: str, body: dict[str, Any]):
        super().__init__(f"{status} {title}: {detail}")
        self.status = status
        self.type = type
        self.title = title
        self.detail = detail
        self.body = body

    @property
    def slug(self) -> str:
        """The last path segment of :attr:`type` (``"not-found"``, ``"invalid-mesh"``, ...)."""
        return self.type.rstrip("/").rsplit("/", 1)[-1]


class NotFound(ApiError):
    """404: the resource does not exist."""


class Conflict(ApiError):
    """409: the request conflicts with the stored state (a name taken, a job finished,
    a category not processed yet, ...)."""


class JobFailed(Exception):
    """:meth:`Client.wait` saw the job end ``failed`` or ``cancelled``; ``job`` is its
    final state, ``job.error`` the reason."""

    def __init__(self, job: JobOut):
        reason = f": {job.error}" if job.error else ""
        super().__init__(f"job {job.id} ({job.kind}) {job.status}{reason}")
        self.job = job


class StageFailed(Exception):
    """:meth:`Client.wait_for_stage` saw the stage's job end ``failed`` or
    ``cancelled``, or nothing left that would do it; ``category`` is the last state
    read."""

    def __init__(self, category: CategoryOut, stage: str, reason: str):
        super().__init__(f"category {category.id}: {stage} {reason}")
        self.category = category
        self.stage = stage


def _error(response: httpx.Response) -> ApiError:
    status = response.status_code
    try:
        body = response.json()
    except ValueError:
        body = None
    if not isinstance(body, dict):
        text = response.text.strip()
        body = {"status": status, "detail": text or response.reason_phrase}
    title = str(body.get("title") or response.reason_phrase or "error")
    detail = body.get("detail")
    if not isinstance(detail, str):
        detail = title if detail is None else str(detail)
    kind = str(body.get("type") or "about:blank")
    cls = {404: NotFound, 409: Conflict}.get(status, ApiError)
    return cls(status, kind, title, detail, body)


def _jsonable(value: Any) -> Any:
    """Models, numpy arrays and scalars, tuples → plain JSON values."""
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json", exclude_none=True)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars, without importing numpy
        return value.tolist()
    return value


def _query(**params: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in params.items():
        if v is None:
            continue
        out[k] = ("true" if v else "false") if isinstance(v, bool) else v
    return out


def _job_id(job: JobOut | int) -> int:
    return job.id if isinstance(job, JobOut) else int(job)


def _sleep_until(deadline: float | None, poll: float, timed_out: str) -> None:
    """Sleep one poll interval, never past ``deadline`` (``time.monotonic()``; None =
    no deadline); raise :class:`TimeoutError` saying ``timed_out`` once it is reached."""
    if deadline is None:
        time.sleep(poll)
        return
    left = deadline - time.monotonic()
    if left <= 0:
        raise TimeoutError(timed_out)
    time.sleep(min(poll, left))


class Client:
    """The segxfer API v1 over HTTP.

    Parameters
    ----------
    base_url : str, optional
        The service's root URL. Default: ``$SEGXFER_URL``, else
        ``http://127.0.0.1:8000`` (or, when ``http`` is given, that client's own
        ``base_url``).
    timeout : float
        Seconds per request (connect, read, write) of the client made here (a client
        passed as ``http`` keeps its own).
    http : httpx.Client, optional
        A client to send requests with — e.g. a ``starlette.testclient.TestClient`` in
        tests; it is not closed by :meth:`close`.
    api_key : str, optional
        Sent as ``Authorization: Bearer <key>`` on every request. Default:
        ``$SEGXFER_API_KEY``; none (an open service) when that is unset or empty. The
        attribute :attr:`api_key` may be changed later.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        base_url: str | None = None,
        *,
        timeout: float = 30.0,
        http: httpx.Client | None = None,
        api_key: str | None = None,
    ) -> None:
        self.api_key = api_key or os.environ.get("SEGXFER_API_KEY") or None
        self._owned = http is None
        if http is None:
            self.base_url = (base_url or os.environ.get("SEGXFER_URL") or DEFAULT_URL).rstrip("/")
            self._http = httpx.Client(base_url=self.base_url, timeout=timeout)
            self._prefix = ""
        else:
            self._http = http
            self.base_url = (base_url or str(http.base_url)).rstrip("/")
            self._prefix = base_url.rstrip("/") if base_url else ""
        self.timeout = timeout

    # ------------------------------------------------------------------ plumbing

    def close(self) -> None:
        """Close the connection pool (not a client passed as ``http``)."""
        if self._owned:
            self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.base_url!r})"

    def _auth_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self._http.request(
            method, self._prefix + path, headers=self._auth_headers(), **kwargs
        )
        if response.is_error:
            raise _error(response)
        return response

    def _get(self, path: str, **params: Any) -> Any:
        return self._request("GET", path, params=_query(**params)).json()

    def _post(self, path: str, body: Any = None, **kwargs: Any) -> Any:
        return self._request("POST", path, json=_jsonable(body), **kwargs).json()

    def _pages(self, path: str, model: type[M], **params: Any) -> Iterator[M]:
        cursor = None
        while True:
            page = self._get(path, cursor=cursor, **params)
            for item in page["items"]:
                yield model.model_validate(item)
            cursor = page.get("next_cursor")
            if not cursor:
                return

    @staticmethod
    def _page(data: Any, model: type[M]) -> Page[M]:
        return Page[model].model_validate(data)  # type: ignore[valid-type]

    # ------------------------------------------------------------------ health

    def health(self) -> dict[str, Any]:
        """``GET /healthz``: ``{"status": "ok"}`` while the process answers."""
        return self._get("/healthz")

    def ready(self) -> dict[str, Any]:
        """``GET /readyz``: database reachable and migrated (else :class:`ApiError` 503)."""
        return self._get("/readyz")

    # ------------------------------------------------------------------ categories

    def create_category(self, name: str, params: Mapping[str, Any] | None = None) -> CategoryOut:
        """Create a category (:class:`Conflict` when the name is taken). ``params``
        override the library defaults (``seed``, ``segmentation``, ...); at most one of
        ``physical_size``, ``scale`` or ``units`` (``"mm"``, ``"cm"``, ``"m"``, ``"in"``)
        says how the files' coordinates become metres (none: they are metres)."""
        body = {"name": name, "params": dict(params or {})}
        return CategoryOut.model_validate(self._post("/v1/categories", body))

    def iter_categories(self, page_size: int = 100) -> Iterator[CategoryOut]:
        """Every category, oldest first, following the pages."""
        return self._pages("/v1/categories", CategoryOut, limit=page_size)

    def categories(self) -> list[CategoryOut]:
        """Every category (all pages), oldest first."""
        return list(self.iter_categories())

    def category(self, category_id: int) -> CategoryOut:
        """A category with its status, counts and stages (which of segmented,
        clustered, aligned are done)."""
        return CategoryOut.model_validate(self._get(f"/v1/categories/{int(category_id)}"))

    def wait_for_stage(
        self,
        category_id: int,
        stage: str = "clustered",
        timeout: float | None = None,
        poll: float = 0.5,
        on_progress: Callable[[CategoryOut], Any] | None = None,
    ) -> CategoryOut:
        """Poll a category until ``stage`` (one of :data:`STAGES`) is done; return it.

        ``clustered`` (the default) is when the category takes grasps; ``aligned``
        also waits for the ahead-of-time registration of its segment pairs, which
        grasps do not need. ``on_progress`` is called with every state read.

        Raises
        ------
        StageFailed
            The stage's last job failed or was cancelled, or the stage has not
            started while every stage before it is done and no job will start it.
        TimeoutError
            Not done after ``timeout`` seconds.
        ValueError
            ``stage`` is not one of :data:`STAGES`.
        """
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            cat = self.category(category_id)
            if on_progress is not None:
                on_progress(cat)
            if cat.stages is None:
                raise StageFailed(cat, stage, "unknown: the service reports no stages")
            state = getattr(cat.stages, stage)
            if state.state == "done":
                return cat
            if state.state in ("failed", "cancelled"):
                raise StageFailed(cat, stage, f"{state.state} (job {state.job_id})")
            before = STAGES[: STAGES.index(stage)]
            if state.state == "not_started" and all(
                getattr(cat.stages, b).state == "done" for b in before
            ):
                raise StageFailed(cat, stage, "not started, and no job is queued to do it")
            _sleep_until(
                deadline,
                poll,
                f"category {category_id}: {stage} still {state.state} after {timeout} s",
            )

    def clusters(self, category_id: int) -> list[ClusterOut]:
        """The category's clusters with their segments and affordance labels."""
        data = self._get(f"/v1/categories/{int(category_id)}/clusters")
        return [ClusterOut.model_validate(c) for c in data]

    # ------------------------------------------------------------------ meshes

    def upload(
        self,
        category_id: int,
        files: FileSpec | Iterable[FileSpec],
        *,
        units: str | None = None,
        scale: float | None = None,
        physical_size: float | None = None,
    ) -> UploadOut:
        """Upload mesh files (OFF, OBJ, STL, PLY, GLB) or zips of them into a category.

        ``files`` are paths or ``(file name, bytes)`` pairs (the name's suffix gives
        the format). All or nothing: one invalid file rejects the whole upload
        (:class:`ApiError` 422 naming it). ``units``, ``scale`` or ``physical_size``
        (at most one) size these files when the category declares no size (or the
        same one; a different one is a 422). Returns the stored meshes (``created``
        false for a file already there, ``warnings`` e.g. a scaled size over 1 m) and
        the jobs that process them.
        """
        if isinstance(files, (str, os.PathLike)) or (
            isinstance(files, tuple) and len(files) == 2 and isinstance(files[1], bytes)
        ):
            files = [files]  # type: ignore[list-item]
        parts = []
        for f in files:  # type: ignore[union-attr]
            if isinstance(f, tuple):
                name, data = f
            else:
                path = Path(f)
                name, data = path.name, path.read_bytes()
            parts.append(("files", (name, data, "application/octet-stream")))
        if not parts:
            raise ValueError("upload: no files given")
        size = {"units": units, "scale": scale, "physical_size": physical_size}
        form = {k: str(v) for k, v in size.items() if v is not None}
        data = self._request(
            "POST", f"/v1/categories/{int(category_id)}/meshes", files=parts, data=form or None
        )
        return UploadOut.model_validate(data.json())

    def iter_meshes(self, category_id: int, page_size: int = 100) -> Iterator[MeshOut]:
        """The category's meshes in upload order, following the pages."""
        return self._pages(f"/v1/categories/{int(category_id)}/meshes", MeshOut, limit=page_size)

    def meshes(self, category_id: int) -> list[MeshOut]:
        """Every mesh of a category (all pages), in upload order."""
        return list(self.iter_meshes(category_id))

    def mesh(self, mesh_id: int) -> MeshOut:
        return MeshOut.model_validate(self._get(f"/v1/meshes/{int(mesh_id)}"))

    def download(self, mesh_id: int) -> bytes:
        """The uploaded file, byte for byte."""
        return self._request("GET", f"/v1/meshes/{int(mesh_id)}/file").content

    def segmentation(self, mesh_id: int) -> SegmentationOut:
        """Per-face segment labels (:class:`Conflict` while not segmented)."""
        return SegmentationOut.model_validate(self._get(f"/v1/meshes/{int(mesh_id)}/segmentation"))

    def segments(self, mesh_id: int) -> list[SegmentOut]:
        """The mesh's segments with their clusters (:class:`Conflict` while not segmented)."""
        data = self._get(f"/v1/meshes/{int(mesh_id)}/segments")
        return [SegmentOut.model_validate(s) for s in data]

    # ------------------------------------------------------------------ grasps

    def add_grasps(
        self,
        mesh_id: int,
        grasps: Sequence[Mapping[str, Any] | BaseModel],
        *,
        kind: str = "human",
        propagate: bool = True,
        replan: bool = False,
        labels: Sequence[str] = (),
    ) -> GraspsCreated:
        """Add grasps to a mesh, each ``{"center": [x, y, z], "axis": [x, y, z]}`` or
        ``{"contacts": [{"point": [...]}, {"face": f, "barycentric": [...]}]}`` (metres;
        numpy arrays are fine). ``labels`` are task labels given to every new grasp.
        With ``propagate`` the answer's ``job`` transfers them across the category
        (:class:`Conflict` while the category is not processed)."""
        body = {
            "grasps": list(grasps),
            "kind": kind,
            "propagate": propagate,
            "replan": replan,
            "labels": list(labels),
        }
        return GraspsCreated.model_validate(self._post(f"/v1/meshes/{int(mesh_id)}/grasps", body))

    def sample(
        self,
        mesh_id: int,
        n: int = 20,
        seed: int = 0,
        *,
        propagate: bool = True,
        replan: bool = False,
    ) -> JobOut:
        """Queue sampling ``n`` antipodal grasps on a mesh (then their propagation)."""
        body = {"n": n, "seed": seed, "propagate": propagate, "replan": replan}
        return JobOut.model_validate(self._post(f"/v1/meshes/{int(mesh_id)}/grasps/sample", body))

    def transfer(self, grasp_id: int, replan: bool = False) -> JobOut:
        """Queue (re-)transferring an original grasp to every matching segment."""
        data = self._post(f"/v1/grasps/{int(grasp_id)}/transfer", {"replan": replan})
        return JobOut.model_validate(data)

    def grasp(self, grasp_id: int, provenance: bool = True) -> GraspDetail:
        """A grasp with its label names and, with ``provenance``, its lineage up (to the
        original) and down (every grasp transferred from it)."""
        data = self._get(f"/v1/grasps/{int(grasp_id)}", provenance=provenance)
        return GraspDetail.model_validate(data)

    def grasp_transfers(self, grasp_id: int) -> list[TransferOut]:
        """Every transfer attempted from a grasp, failures (with their reason) included."""
        data = self._get(f"/v1/grasps/{int(grasp_id)}/transfers")
        return [TransferOut.model_validate(t) for t in data]

    @staticmethod
    def _grasps_path(mesh_id: int | None, category_id: int | None) -> str:
        if (mesh_id is None) == (category_id is None):
            raise ValueError("give exactly one of mesh_id and category_id")
        if mesh_id is not None:
            return f"/v1/meshes/{int(mesh_id)}/grasps"
        return f"/v1/categories/{int(category_id)}/grasps"  # type: ignore[arg-type]

    def grasps(
        self,
        mesh_id: int | None = None,
        category_id: int | None = None,
        *,
        label: str | None = None,
        min_robustness: float | None = None,
        kind: str | None = None,
        cluster: int | None = None,
        min_confidence: float | None = None,
        limit: int = 50,
        cursor: str | None = None,
        labels: bool = False,
    ) -> Page[GraspOut]:
        """One page of the grasps of a mesh or a category, most robust first.

        Filters: ``label`` (a task or affordance label they carry), ``min_robustness``,
        ``kind`` (``human``, ``sampled``, ``imported``, ``transferred``), ``cluster``,
        ``min_confidence`` (transferred grasps predicted to work at least that likely;
        originals pass).
        ``labels`` lists each grasp's label names. Pass the page's ``next_cursor`` as
        ``cursor`` for the next page, or use :meth:`iter_grasps`.
        """
        data = self._get(
            self._grasps_path(mesh_id, category_id),
            label=label,
            min_robustness=min_robustness,
            kind=kind,
            cluster=cluster,
            min_confidence=min_confidence,
            limit=limit,
            cursor=cursor,
            labels=labels,
        )
        return self._page(data, GraspOut)

    def iter_grasps(
        self,
        mesh_id: int | None = None,
        category_id: int | None = None,
        *,
        label: str | None = None,
        min_robustness: float | None = None,
        kind: str | None = None,
        cluster: int | None = None,
        min_confidence: float | None = None,
        limit: int = 50,
        labels: bool = False,
    ) -> Iterator[GraspOut]:
        """Every grasp :meth:`grasps` matches, page after page (``limit`` per page)."""
        return self._pages(
            self._grasps_path(mesh_id, category_id),
            GraspOut,
            label=label,
            min_robustness=min_robustness,
            kind=kind,
            cluster=cluster,
            min_confidence=min_confidence,
            limit=limit,
            labels=labels,
        )

    # ------------------------------------------------------------------ labels

    def label_grasp(self, grasp_id: int, name: str) -> LabelCreated:
        """Give a grasp a task label; it reaches every grasp of the grasp's lineage."""
        data = self._post(f"/v1/grasps/{int(grasp_id)}/labels", {"name": name})
        return LabelCreated.model_validate(data)

    def label_cluster(self, cluster_id: int, name: str) -> LabelCreated:
        """Give a cluster an affordance label; the grasps on its segments carry it."""
        data = self._post(f"/v1/clusters/{int(cluster_id)}/labels", {"name": name})
        return LabelCreated.model_validate(data)

    def grasp_labels(self, grasp_id: int) -> list[LabelOut]:
        """The labels a grasp carries, direct and propagated (with their origin)."""
        return [LabelOut.model_validate(x) for x in self._get(f"/v1/grasps/{int(grasp_id)}/labels")]

    def cluster_labels(self, cluster_id: int) -> list[LabelOut]:
        data = self._get(f"/v1/clusters/{int(cluster_id)}/labels")
        return [LabelOut.model_validate(x) for x in data]

    def remove_label(self, label_id: int) -> None:
        """Remove a direct label and everything it propagated (:class:`Conflict` for a
        propagated copy: remove its origin)."""
        self._request("DELETE", f"/v1/labels/{int(label_id)}")

    def labels(
        self,
        name: str | None = None,
        *,
        kind: str | None = None,
        target: str | None = None,
        direct_only: bool = True,
        limit: int = 50,
        cursor: str | None = None,
    ) -> Page[LabelOut]:
        """One page of labels (``kind``: task/affordance, ``target``: grasp/cluster)."""
        data = self._get(
            "/v1/labels",
            name=name,
            kind=kind,
            target=target,
            direct_only=direct_only,
            limit=limit,
            cursor=cursor,
        )
        return self._page(data, LabelOut)

    def iter_labels(
        self,
        name: str | None = None,
        *,
        kind: str | None = None,
        target: str | None = None,
        direct_only: bool = True,
        limit: int = 100,
    ) -> Iterator[LabelOut]:
        return self._pages(
            "/v1/labels",
            LabelOut,
            name=name,
            kind=kind,
            target=target,
            direct_only=direct_only,
            limit=limit,
        )

    # ------------------------------------------------------------------ jobs

    def job(self, job: JobOut | int) -> JobOut:
        """A job's current state: status, progress, result or error."""
        return JobOut.model_validate(self._get(f"/v1/jobs/{_job_id(job)}"))

    def jobs(
        self,
        status: str | None = None,
        kind: str | None = None,
        category: int | None = None,
        limit: int = 50,
        cursor: str | None = None,
    ) -> Page[JobOut]:
        """One page of jobs, newest first (``status``: queued, running, succeeded,
        failed, cancelled; ``category``: jobs of that category)."""
        data = self._get(
            "/v1/jobs", status=status, kind=kind, category=category, limit=limit, cursor=cursor
        )
        return self._page(data, JobOut)

    def iter_jobs(
        self,
        status: str | None = None,
        kind: str | None = None,
        category: int | None = None,
        limit: int = 100,
    ) -> Iterator[JobOut]:
        return self._pages(
            "/v1/jobs", JobOut, status=status, kind=kind, category=category, limit=limit
        )

    def process_category(self, category_id: int, force: bool = False) -> JobOut:
        """Queue the category's segmentation again (after a failed or cancelled one;
        ``force`` re-segments a ready one); :class:`Conflict` when one is queued or
        running, or there is nothing to do."""
        return JobOut.model_validate(
            self._post(f"/v1/categories/{category_id}/process", params=_query(force=force))
        )

    def cancel_job(self, job: JobOut | int) -> JobOut:
        """Cancel a queued or running job (:class:`Conflict` when it already finished)."""
        return JobOut.model_validate(self._post(f"/v1/jobs/{_job_id(job)}/cancel"))

    def wait(
        self,
        job: JobOut | int,
        timeout: float | None = None,
        poll: float = 0.5,
        on_progress: Callable[[JobOut], Any] | None = None,
    ) -> JobOut:
        """Poll a job until it ends; return its final state.

        ``on_progress`` is called with the job's state after every poll (the last call
        sees the final state). A job waiting to be retried after a failed attempt is
        still ``queued``, and waited for.

        Raises
        ------
        JobFailed
            The job ended ``failed`` or ``cancelled`` (``.job.error`` says why).
        TimeoutError
            It had not ended after ``timeout`` seconds (it goes on running).
        """
        job_id = _job_id(job)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            state = self.job(job_id)
            if on_progress is not None:
                on_progress(state)
            if state.status in FINAL_STATES:
                if state.status != "succeeded":
                    raise JobFailed(state)
                return state
            _sleep_until(
                deadline,
                poll,
                f"job {job_id} ({state.kind}) still {state.status} after {timeout} s",
            )

    # ------------------------------------------------------------------ exports and imports

    def _download(self, path: str, dest: Path, **params: Any) -> httpx.Response:
        """Stream a GET into ``dest`` (a 2xx other than 200 is returned unread)."""
        with self._http.stream(
            "GET", self._prefix + path, params=_query(**params), headers=self._auth_headers()
        ) as r:
            if r.is_error:
                r.read()
                raise _error(r)
            if r.status_code != 200:
                r.read()
                return r
            with Path(dest).open("wb") as f:
                for chunk in r.iter_bytes():
                    f.write(chunk)
            return r

    def export(
        self,
        category_id: int,
        dest: str | os.PathLike[str],
        format: str = "jsonl",
        *,
        timeout: float | None = None,
        on_progress: Callable[[JobOut], Any] | None = None,
    ) -> Path:
        """Export a category to the file ``dest``: ``jsonl`` (JSON Lines), or a zip of
        ``acronym`` HDF5, ``glb`` or ``graspnet`` ``.npy`` files with a manifest.

        A large category is exported by a job (the service answers 202): it is waited
        for (``timeout``, ``on_progress`` as in :meth:`wait`) and its file downloaded.
        Returns ``dest``.
        """
        dest = Path(dest)
        r = self._download(f"/v1/categories/{int(category_id)}/export", dest, format=format)
        if r.status_code == 202:
            job = self.wait(JobOut.model_validate(r.json()), timeout, on_progress=on_progress)
            self._download(f"/v1/exports/{job.id}", dest)
        return dest

    @staticmethod
    def _file(source: FileSpec) -> tuple[str, bytes]:
        if isinstance(source, tuple):
            return source
        path = Path(source)
        return path.name, path.read_bytes()

    def import_category(self, source: FileSpec, name: str | None = None) -> CategoryImported:
        """Re-create a category from its JSON Lines export (a path or ``(name, bytes)``):
        meshes, grasps with their lineage and provenance, task labels; ``name``
        overrides the exported name. The returned jobs segment the new meshes."""
        file_name, data = self._file(source)
        r = self._request(
            "POST",
            "/v1/categories/import",
            params=_query(name=name),
            files={"file": (file_name, data, "application/x-ndjson")},
        )
        return CategoryImported.model_validate(r.json())

    def import_grasps(
        self,
        mesh_id: int,
        source: FileSpec,
        format: str = "acronym",
        *,
        tcp_offset: float | None = None,
        successful_only: bool = True,
        propagate: bool = False,
    ) -> GraspsImported:
        """Import ACRONYM-style grasps (an ``.h5`` path or ``(name, bytes)``) onto a mesh
        as kind ``imported`` (see ``POST /v1/meshes/{id}/grasps/import``)."""
        file_name, data = self._file(source)
        r = self._request(
            "POST",
            f"/v1/meshes/{int(mesh_id)}/grasps/import",
            params=_query(
                format=format,
                tcp_offset=tcp_offset,
                successful_only=successful_only,
                propagate=propagate,
            ),
            files={"file": (file_name, data, "application/x-hdf5")},
        )
        return GraspsImported.model_validate(r.json())
