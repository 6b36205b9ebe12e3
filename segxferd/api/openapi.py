"""The OpenAPI document as users read it: examples on every body, problem+json on
every error, docs pages that work offline.

:func:`install_openapi` replaces the app's ``openapi()`` with one that post-processes
FastAPI's document once:

- every error response (4xx, 5xx) of every operation is ``application/problem+json``
  with the :class:`ProblemOut` schema and an example of its status; every operation
  documents ``500``, and one with an id in its path ``404``; FastAPI's
  ``HTTPValidationError`` (which the API never sends) is replaced by the problem with
  its ``errors`` member;
- every schema of a request or response body gets an example from :data:`EXAMPLES`
  (each validated against its model by the tests), and every JSON request and
  success response an ``example`` built from it.

The Swagger UI and ReDoc assets come from the ``fastapi-offline`` package and are
served by the app itself (``/static-offline-docs``): ``/docs`` and ``/redoc`` need no
network.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel, ConfigDict, Field

from segxferd.api import export_schemas as xs
from segxferd.api import schemas as s

__all__ = ["EXAMPLES", "ProblemOut", "install_openapi"]

_TIME = "2026-12-17T08:00:00Z"
_SHA = "9f2c1e7d4b3a58c6e0f1a2b3c4d5e6f708192a3b4c5d6e7f8091a2b3c4d5e6f7"


class ProblemOut(BaseModel):
    """An error (RFC 9457 problem details), the body of every 4xx and 5xx answer."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(
        description="https://segxfer.dev/problems/<slug>; the slug names the kind of error"
    )
    title: str = Field(description="the HTTP status phrase")
    status: int
    detail: str = Field(description="what went wrong, naming the field, row or file")
    instance: str | None = Field(default=None, description="the request path")
    request_id: str | None = Field(
        default=None, description="500 only: the id the server's log line carries"
    )
    errors: list[dict[str, Any]] | None = Field(
        default=None, description="422 validation: each bad field's loc, msg and type"
    )
    field: str | None = Field(default=None, description="the request field at fault")
    file: str | None = Field(default=None, description="uploads: the file at fault")


def _job(**kw: Any) -> dict[str, Any]:
    job = {
        "id": 3,
        "kind": "segment_category",
        "status": "queued",
        "priority": "bulk",
        "payload": {"category_id": 2, "force": False},
        "result": None,
        "error": None,
        "attempts": 0,
        "max_attempts": 3,
        "progress": 0.0,
        "progress_message": None,
        "lease_owner": None,
        "created_at": _TIME,
        "started_at": None,
        "finished_at": None,
        "updated_at": _TIME,
    }
    job.update(kw)
    return job


_MESH = {
    "id": 5,
    "category_id": 2,
    "name": "mug_01.off",
    "sha256": _SHA,
    "format": "off",
    "n_vertices": 1202,
    "n_faces": 2400,
    "n_input_faces": None,
    "bbox_min": [-0.045, -0.06, 0.0],
    "bbox_max": [0.045, 0.06, 0.1],
    "scale": 1.0,
    "units": "m",
    "segmented": True,
    "created_at": _TIME,
}
_GRASP = {
    "id": 41,
    "mesh_id": 6,
    "segment_id": 12,
    "cluster_id": 2,
    "kind": "transferred",
    "parent_id": 17,
    "root_id": 17,
    "contacts": [
        {"face": 812, "barycentric": [0.2, 0.3, 0.5], "point": [0.071, -0.006, 0.052]},
        {"face": 1190, "barycentric": [0.6, 0.1, 0.3], "point": [0.071, 0.006, 0.052]},
    ],
    "center": [0.071, 0.0, 0.052],
    "axis": [0.0, 1.0, 0.0],
    "width": 0.012,
    "pose": [
        [0.0, 1.0, 0.0, 0.071],
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, 0.052],
        [0.0, 0.0, 0.0, 1.0],
    ],
    "robustness": 0.86,
    "confidence": 0.93,
    "created_at": _TIME,
    "labels": ["pour"],
}
_TRANSFER = {
    "id": 30,
    "source_grasp_id": 17,
    "result_grasp_id": 41,
    "target_mesh_id": 6,
    "source_segment_id": 10,
    "target_segment_id": 12,
    "method": "segment",
    "contacts": "jaws",
    "transform": [
        [1.0, 0.0, 0.0, 0.002],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, -0.001],
        [0.0, 0.0, 0.0, 1.0],
    ],
    "lcp": 0.91,
    "rms": 0.0011,
    "path": "frames",
    "status": "succeeded",
    "reason": None,
    "repaired": False,
    "fallback": None,
    "seconds": 0.21,
    "created_at": _TIME,
}
_LABEL = {
    "id": 8,
    "target": "grasp",
    "grasp_id": 17,
    "cluster_id": None,
    "name": "pour",
    "kind": "task",
    "origin_label_id": None,
    "direct": True,
    "created_at": _TIME,
}
_CATEGORY = {
    "id": 2,
    "name": "mugs",
    "params": {"seed": 0, "physical_size": 0.12},
    "status": "ready",
    "error": None,
    "counts": {
        "meshes": 20,
        "segmented_meshes": 20,
        "segments": 41,
        "clusters": 2,
        "grasps": 39,
        "transferred_grasps": 38,
        "active_jobs": 1,
    },
    "stages": {
        "segmented": {"state": "done", "job_id": 3, "progress": 1.0},
        "clustered": {"state": "done", "job_id": 3, "progress": 1.0},
        "aligned": {"state": "running", "job_id": 4, "progress": 0.41},
    },
    "created_at": _TIME,
    "updated_at": _TIME,
}

#: One example per body model, as the API sends or takes it.
EXAMPLES: dict[type[BaseModel], dict[str, Any]] = {
    s.CategoryCreate: {"name": "mugs", "params": {"seed": 0, "physical_size": 0.12}},
    s.CategoryCounts: dict(_CATEGORY["counts"]),
    s.CategoryStages: dict(_CATEGORY["stages"]),
    s.StageOut: dict(_CATEGORY["stages"]["aligned"]),
    s.CategoryOut: _CATEGORY,
    s.MeshOut: _MESH,
    s.UploadedMesh: {**_MESH, "created": True},
    s.JobOut: _job(),
    s.UploadOut: {"meshes": [{**_MESH, "created": True}], "jobs": [_job()]},
    s.SegmentationOut: {
        "mesh_id": 5,
        "n_segments": 2,
        "labels": [0, 0, 1, 1, 0],
        "input_labels": None,
    },
    s.SegmentOut: {
        "id": 10,
        "mesh_id": 5,
        "index": 1,
        "n_faces": 310,
        "area": 0.0041,
        "perimeter": 0.21,
        "cut_cost": 0.034,
        "eigenvalues": [0.61, 0.27, 0.12],
        "cluster_id": 2,
    },
    s.LabelOut: _LABEL,
    s.LabelCreate: {"name": "pour"},
    s.LabelCreated: {**_LABEL, "propagated": 19},
    s.ClusterOut: {
        "id": 2,
        "category_id": 2,
        "index": 1,
        "segment_ids": [10, 12, 14],
        "labels": [{**_LABEL, "target": "cluster", "grasp_id": None, "cluster_id": 2}],
    },
    s.FaceContact: {"face": 812, "barycentric": [0.2, 0.3, 0.5]},
    s.PointContact: {"point": [0.071, -0.006, 0.052]},
    s.ContactsGrasp: {
        "contacts": [
            {"face": 812, "barycentric": [0.2, 0.3, 0.5]},
            {"point": [0.071, 0.006, 0.052]},
        ]
    },
    s.CenterAxisGrasp: {"center": [0.071, 0.0, 0.052], "axis": [0.0, 1.0, 0.0]},
    s.GraspsCreate: {
        "grasps": [{"center": [0.071, 0.0, 0.052], "axis": [0.0, 1.0, 0.0]}],
        "kind": "human",
        "propagate": True,
        "labels": ["pour"],
    },
    s.SampleRequest: {"n": 20, "seed": 0, "propagate": True, "replan": False},
    s.TransferRequest: {"replan": False},
    s.ContactOut: {"face": 812, "barycentric": [0.2, 0.3, 0.5], "point": [0.071, -0.006, 0.052]},
    s.GraspOut: _GRASP,
    s.TransferOut: _TRANSFER,
    s.ProvenanceStep: {"grasp": _GRASP, "transfer": _TRANSFER, "depth": 1},
    s.Provenance: {"up": [], "down": [{"grasp": _GRASP, "transfer": _TRANSFER, "depth": 1}]},
    s.GraspDetail: {
        **_GRASP,
        "kind": "human",
        "parent_id": None,
        "confidence": None,
        "provenance": {"up": [], "down": [{"grasp": _GRASP, "transfer": _TRANSFER, "depth": 1}]},
    },
    s.GraspsCreated: {
        "grasps": [{**_GRASP, "kind": "human", "parent_id": None, "confidence": None}],
        "job": _job(kind="propagate_grasps", payload={"grasp_ids": [17], "replan": False}),
    },
    xs.CategoryImported: {
        "category": {**_CATEGORY, "id": 7, "status": "pending", "counts": None, "stages": None},
        "mesh_ids": [31, 32, 33, 34],
        "grasps": 40,
        "transfers": 36,
        "labels": 1,
        "cluster_labels_skipped": 0,
        "transfers_merged": 0,
        "jobs": [_job(id=51, payload={"category_id": 7, "force": False})],
    },
    xs.GraspsImported: {
        "mesh_id": 5,
        "grasp_ids": [61, 62, 63],
        "read": 4,
        "unsuccessful": 0,
        "skipped": {"width": 1},
        "tcp_offset": 0.1034,
        "scale_factor": 1.0,
        "jobs": [],
    },
    s.HealthOut: {"status": "ok"},
    s.ReadyOut: {"status": "ready", "database": "sqlite", "schema": "0006"},
    ProblemOut: {
        "type": "https://segxfer.dev/problems/not-found",
        "title": "Not Found",
        "status": 404,
        "detail": "mesh 4242 not found",
        "instance": "/v1/meshes/4242",
    },
}

#: Multipart bodies (file uploads): an example of their fields for the docs.
_MULTIPART_EXAMPLE = {"files": ["mug_01.off", "mugs.zip"]}

#: The problem example of each status the API answers.
_PROBLEMS: dict[int, tuple[str, str]] = {
    400: ("unsafe-archive", "mugs.zip: member '../x.off' points outside the archive ('..')"),
    401: ("unauthorized", "missing API key: send Authorization: Bearer <key>"),
    403: ("forbidden", "this API key lacks the write scope"),
    408: ("body-timeout", "the request body sent nothing for 30 s"),
    404: ("not-found", "mesh 4242 not found"),
    409: ("not-ready", "sampling grasps on mesh 5: category 2 is processing, not ready"),
    413: ("too-large", "mug.off: 212 MB, over the limit of 200 MB (SEGXFER_MAX_UPLOAD_BYTES)"),
    415: ("unsupported-file-type", "notes.txt: not a mesh file (OFF, OBJ, STL, PLY, GLB, zip)"),
    422: ("validation", "body.n: Input should be less than or equal to 1000"),
    500: ("internal", "internal server error"),
    503: ("not-ready", "database unavailable (OperationalError); retry later"),
}


#: What any operation may answer, documented on each (an operation documenting the
#: status itself keeps its own description): the transport and service-wide limits
#: (``segxferd/api/http_limits.py``, ``limits.py``), the database being unavailable,
#: access (API keys, when configured) and a server fault.
COMMON_RESPONSES: dict[int, str] = {
    400: "the request cannot be read (a malformed body or cursor)",
    401: "no valid API key (when the service requires keys)",
    403: "the API key lacks the scope this operation needs",
    408: "the request body stalled (SEGXFER_BODY_TIMEOUT_SECONDS)",
    413: "the request body is over its limit",
    422: "a request field is invalid (each named in errors)",
    503: "the database is unavailable or the service is busy: retry after Retry-After",
    500: "a server fault (logged with the request id)",
}
#: Only operations taking parameters or a body can send something invalid.
INPUT_RESPONSES = frozenset({400, 422})
#: Only operations with a request body can have it stall.
BODY_RESPONSES = frozenset({408})


def _problem_example(status: int) -> dict[str, Any]:
    slug, detail = _PROBLEMS.get(status, ("http", HTTPStatus(status).phrase.lower()))
    body: dict[str, Any] = {
        "type": f"https://segxfer.dev/problems/{slug}",
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
        "instance": "/v1/...",
    }
    if status == 500:
        body["request_id"] = "4bf92f3577b34da6a3ce929d0e0e4736"
    if status == 422 and slug == "validation":
        body["errors"] = [
            {"loc": ["body", "n"], "msg": detail.split(": ", 1)[1], "type": "less_than_equal"}
        ]
    return body


def _model_examples() -> dict[str, Any]:
    """Component name → example (``Page[X]`` pages built from ``X``'s)."""
    out: dict[str, Any] = {model.__name__: ex for model, ex in EXAMPLES.items()}
    for model, ex in EXAMPLES.items():
        out[f"Page_{model.__name__}_"] = {"items": [ex], "next_cursor": "42"}
    return out


def _example_of(schema: Mapping[str, Any], examples: Mapping[str, Any]) -> Any:
    """The example of a (possibly ``$ref``'d or array) schema, or None."""
    ref = schema.get("$ref")
    if ref:
        return copy.deepcopy(examples.get(ref.rsplit("/", 1)[-1]))
    if schema.get("type") == "array" and "items" in schema:
        item = _example_of(schema["items"], examples)
        return None if item is None else [item]
    return None


def _problem_response(description: str, status: int) -> dict[str, Any]:
    response: dict[str, Any] = {
        "description": description,
        "content": {
            "application/problem+json": {
                "schema": {"$ref": "#/components/schemas/ProblemOut"},
                "example": _problem_example(status),
            }
        },
    }
    if status == 503:
        response["headers"] = {
            "Retry-After": {
                "description": "seconds to wait before retrying (SEGXFER_RETRY_AFTER_SECONDS)",
                "required": True,
                "schema": {"type": "integer", "minimum": 1},
            }
        }
    return response


def _multipart_example(schema: Mapping[str, Any]) -> dict[str, Any]:
    """The example of a multipart form: its file field(s) named by file name."""
    if "files" in schema.get("properties", {}):
        return _MULTIPART_EXAMPLE
    return {"file": "mugs.jsonl"}


def _form_schema(schema: dict[str, Any]) -> None:
    """State what a multipart form can send: a required list has at least one part (no
    part is a missing field), and an optional field is absent rather than ``null`` (a
    form part has no null)."""
    for prop_name, prop in schema.get("properties", {}).items():
        if prop_name in schema.get("required", ()) and prop.get("type") == "array":
            prop.setdefault("minItems", 1)
        variants = prop.get("anyOf")
        if variants and {"type": "null"} in variants:
            rest = [v for v in variants if v != {"type": "null"}]
            if len(rest) == 1:
                del prop["anyOf"]
                prop.update(rest[0])


def _document(doc: dict[str, Any]) -> dict[str, Any]:
    components = doc.setdefault("components", {}).setdefault("schemas", {})
    components.pop("HTTPValidationError", None)
    components.pop("ValidationError", None)
    components["ProblemOut"] = ProblemOut.model_json_schema(
        ref_template="#/components/schemas/{model}"
    )
    examples = _model_examples()
    for name, schema in components.items():
        if name in examples and "examples" not in schema:
            schema["examples"] = [examples[name]]
        elif name.startswith("Body_") and "examples" not in schema:
            schema["examples"] = [_multipart_example(schema)]
        if name.startswith("Body_"):
            _form_schema(schema)
    for path, operations in doc.get("paths", {}).items():
        for operation in operations.values():
            for media, body in operation.get("requestBody", {}).get("content", {}).items():
                if media == "application/json":
                    example = _example_of(body.get("schema", {}), examples)
                    if example is not None:
                        body.setdefault("example", example)
                elif media == "multipart/form-data":
                    ref = body.get("schema", {}).get("$ref", "")
                    form = components.get(ref.rsplit("/", 1)[-1], {})
                    body.setdefault("example", _multipart_example(form))
            responses = operation.setdefault("responses", {})
            if "{" in path and "_id}" in path:
                responses.setdefault("404", {"description": "no such row (the id is named)"})
            has_input = bool(operation.get("parameters") or operation.get("requestBody"))
            for code, description in COMMON_RESPONSES.items():
                if code in INPUT_RESPONSES and not has_input:
                    continue
                if code in BODY_RESPONSES and "requestBody" not in operation:
                    continue
                responses.setdefault(str(code), {"description": description})
            for code, response in list(responses.items()):
                status = int(code)
                if status >= 400:
                    phrase = response.get("description") or HTTPStatus(status).phrase
                    if phrase == "Validation Error":
                        phrase = "a request field is invalid (each named in errors)"
                    responses[code] = _problem_response(phrase, status)
                    continue
                content = response.get("content", {}).get("application/json")
                if content is not None:
                    example = _example_of(content.get("schema", {}), examples)
                    if example is not None:
                        content.setdefault("example", example)
    return doc


def install_openapi(app: FastAPI) -> None:
    """Make ``app.openapi()`` return the post-processed document (built once)."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = _document(build())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
