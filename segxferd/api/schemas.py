"""Pydantic v2 request and response bodies of API v1 (they make the OpenAPI document).

Conventions: lengths in metres, on the mesh's coordinates times its ``scale``; arrays
as JSON lists; times ISO 8601 UTC; a grasp's contacts are ``(face, barycentric)`` on
the mesh's stored (cleaned) triangles, with their ``point`` in metres, and its 4x4
``pose`` follows :data:`segxfer.grasp.POSE_CONVENTION` (stated once, on
``GraspOut.pose``); lists are paged with an opaque ``next_cursor`` (``null`` on the
last page).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, field_validator

from segxfer.conventions import POSE_CONVENTION
from segxferd.store.params import params_json_schema
from segxferd.store.text import plain_text

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


def _integral_float(value: Any) -> Any:
    """``4.0`` as ``4``: JSON Schema counts it an integer, a strict model would not."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


#: An integer of a strict request body: a JSON number with no fraction (``4`` or
#: ``4.0``), never a string or a boolean.
JsonInt = Annotated[int, BeforeValidator(_integral_float)]
T = TypeVar("T")

#: Not blank and no control character: ``store/labels.py`` checks it (its 422 names the
#: character and position); the schema states it so a client (and schemathesis) knows.
_LABEL_PATTERN = r"^[^\x00-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x1f\x7f-\x9f]*$"
_LABEL_NAME = Field(examples=["pour"], json_schema_extra={"pattern": _LABEL_PATTERN})
#: A label name: 1-100 characters (the width of ``labels.name``), no control characters.
LabelName = plain_text(100)
#: A category name: 1-200 characters (``categories.name``), no control characters.
CategoryName = plain_text(200)
#: A job kind as a filter: up to 64 characters (``jobs.kind``), no control characters.
JobKindText = plain_text(64)


class Page(BaseModel, Generic[T]):
    """One page of a list; pass ``next_cursor`` as ``cursor`` for the next one."""

    items: list[T]
    next_cursor: str | None = None


# --------------------------------------------------------------------------- categories


class CategoryCreate(BaseModel):
    """A new category. ``params`` override the library defaults for its meshes."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [{"name": "mugs", "params": {"seed": 0, "physical_size": 0.12}}]
        },
    )

    name: CategoryName
    params: dict[str, Any] = Field(
        default_factory=dict,
        json_schema_extra=params_json_schema(),
        description=(
            "Optional: seed; at most one of physical_size (m, longest extent every mesh is "
            "scaled to), scale (m per file unit) or units ('mm', 'cm', 'm', 'in'; none: "
            "files are taken as metres); segmentation, clustering, gripper, robustness, "
            "transfer, replan, sampler."
        ),
    )

    @field_validator("name")
    @classmethod
    def _strip(cls, v: str) -> str:
        v = v.strip()
        if not v:
            raise ValueError("must not be blank")
        return v

    @field_validator("params")
    @classmethod
    def _integral_seed(cls, v: dict[str, Any]) -> dict[str, Any]:
        """A ``seed`` of ``7.0`` is the integer JSON Schema says it is: stored as ``7``."""
        if "seed" in v:
            v = {**v, "seed": _integral_float(v["seed"])}
        return v


class CategoryCounts(BaseModel):
    meshes: int
    segmented_meshes: int
    segments: int
    clusters: int
    grasps: int
    transferred_grasps: int
    active_jobs: int


class StageOut(BaseModel):
    """Where one stage of a category's processing stands."""

    state: Literal["done", "queued", "running", "failed", "cancelled", "not_started"] = Field(
        description="done: its results are complete (and no job is redoing them); queued, "
        "running: the job named works on it; failed, cancelled: its last job ended so "
        "(job_id names it); not_started: no job has done it yet"
    )
    job_id: int | None = Field(
        default=None, description="the job that works on this stage now, or did last"
    )
    progress: float | None = Field(
        default=None, description="that job's progress in [0, 1] (1 when done)"
    )


class CategoryStages(BaseModel):
    """Which stages of a category's processing are done. A ``ready`` category takes
    grasps once ``clustered`` is done; ``aligned`` (the ahead-of-time registration of
    its segment pairs) may still be running: propagation then registers the pairs it
    needs itself, and interactive jobs run before the alignment job."""

    segmented: StageOut = Field(
        description="every mesh segmented (segment_category, or add_mesh for a mesh "
        "uploaded to a processed category)"
    )
    clustered: StageOut = Field(
        description="segments clustered and the category ready for grasps (the same job "
        "as segmented)"
    )
    aligned: StageOut = Field(
        description="the category's last align_category job succeeded (pairs of meshes "
        "added since are registered when a propagation first needs them)"
    )


class CategoryOut(BaseModel):
    id: int
    name: str
    params: dict[str, Any]
    status: Literal["pending", "processing", "ready", "failed"]
    error: str | None = None
    counts: CategoryCounts | None = None
    stages: CategoryStages | None = None
    created_at: datetime
    updated_at: datetime


# --------------------------------------------------------------------------- meshes


class MeshOut(BaseModel):
    id: int
    category_id: int
    name: str
    sha256: str
    format: str
    n_vertices: int
    n_faces: int
    n_input_faces: int | None = None
    bbox_min: Vec3
    bbox_max: Vec3
    scale: float = Field(
        description="metres per file unit: every grasp, pose and width of the API is on "
        "the file's coordinates times this"
    )
    units: str = Field(
        description="where the scale came from: the files' declared unit (mm, cm, m, in; "
        "the category's or the upload's units), 'scale' or 'physical_size' (those "
        "parameters), or 'm' when nothing was declared (the file taken as metres)"
    )
    segmented: bool
    created_at: datetime


class UploadedMesh(MeshOut):
    created: bool = Field(description="false when the same file was already in the category")
    warnings: list[str] = Field(
        default_factory=list,
        description="e.g. the longest side of the mesh's scaled bounding box is over 1 m or under 1 cm "
        "(a file in other units than declared: set physical_size, scale or units)",
    )


class JobOut(BaseModel):
    id: int
    kind: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    priority: Literal["interactive", "bulk"] = Field(
        default="bulk",
        description="interactive jobs (sampling, propagating grasps) are claimed before "
        "bulk ones (segmentation, alignment, adding a mesh, exports); a long bulk job "
        "yields its worker between chunks while interactive work is queued",
    )
    payload: dict[str, Any]
    result: dict[str, Any] | None = None
    error: str | None = None
    attempts: int
    max_attempts: int
    progress: float
    progress_message: str | None = None
    lease_owner: str | None = None
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    updated_at: datetime


class UploadOut(BaseModel):
    meshes: list[UploadedMesh]
    jobs: list[JobOut]


class SegmentationOut(BaseModel):
    mesh_id: int
    n_segments: int
    labels: list[int] = Field(description="segment index of each stored (cleaned) face")
    input_labels: list[int] | None = Field(
        default=None,
        description="segment index of each face of the uploaded file (-1: dropped as degenerate)",
    )


class SegmentOut(BaseModel):
    id: int
    mesh_id: int
    index: int
    n_faces: int
    area: float
    perimeter: float
    cut_cost: float
    eigenvalues: Vec3
    cluster_id: int | None


class LabelOut(BaseModel):
    id: int
    target: Literal["grasp", "cluster"]
    grasp_id: int | None = None
    cluster_id: int | None = None
    name: str
    kind: Literal["task", "affordance"]
    origin_label_id: int | None = Field(
        default=None, description="the direct label this one was propagated from"
    )
    direct: bool
    created_at: datetime


class ClusterOut(BaseModel):
    id: int
    category_id: int
    index: int
    segment_ids: list[int]
    labels: list[LabelOut]


# --------------------------------------------------------------------------- grasps


class FaceContact(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    face: JsonInt = Field(ge=0)
    barycentric: Vec3


class PointContact(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    point: Vec3


class ContactsGrasp(BaseModel):
    """Two contacts, each a (face, barycentric) or a surface point (metres)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    contacts: Annotated[list[FaceContact | PointContact], Field(min_length=2, max_length=2)]


class CenterAxisGrasp(BaseModel):
    """A jaw line: the jaws close along the unit ``axis`` through ``center`` (metres)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    center: Vec3
    axis: Vec3


class GraspsCreate(BaseModel):
    """Grasps to add to a mesh; with ``propagate`` a job transfers them across the category."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "grasps": [{"center": [0.0, 0.0, 0.05], "axis": [1.0, 0.0, 0.0]}],
                    "kind": "human",
                    "propagate": True,
                    "labels": ["pour"],
                }
            ]
        },
    )
    grasps: Annotated[list[ContactsGrasp | CenterAxisGrasp], Field(min_length=1, max_length=1000)]
    kind: Literal["human", "imported"] = "human"
    propagate: StrictBool = True
    replan: StrictBool = False
    labels: list[Annotated[LabelName, _LABEL_NAME]] = Field(
        default_factory=list, description="task labels given to every new grasp"
    )


class SampleRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    n: JsonInt = Field(default=20, ge=1, le=1000)
    seed: JsonInt = Field(default=0, ge=0, le=2**63 - 1, description="seeds the sampler")
    propagate: StrictBool = True
    replan: StrictBool = False


class TransferRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    replan: StrictBool = False


class ContactOut(BaseModel):
    face: int = Field(description="index of the stored (cleaned) triangle the contact is on")
    barycentric: Vec3 = Field(description="barycentric coordinates on that triangle")
    point: Vec3 = Field(
        description="the contact point: metres, mesh frame, the mesh's scale applied "
        "(what the barycentric coordinates give on the scaled triangle)"
    )


#: The robustness an API grasp carries, in words (the README's "Robustness" has more).
ROBUSTNESS_DESCRIPTION = (
    "Estimated probability that the grasp holds (force closure) under the uncertainty "
    "model of the category's robustness parameters: object and gripper pose perturbed "
    "(default sigma 5 mm per axis and 0.1 rad per rotation-vector component, each), "
    "friction 0.5 +- 0.1, the jaws closed again in every sample. The share of n_samples "
    "(default 50) Monte Carlo samples in force closure, so its standard error is "
    "sqrt(R (1 - R) / n_samples), at most 0.071 with 50. Null until the propagation job "
    "has evaluated it."
)


class GraspOut(BaseModel):
    id: int
    mesh_id: int
    segment_id: int | None
    cluster_id: int | None
    kind: Literal["human", "sampled", "imported", "transferred"]
    parent_id: int | None
    root_id: int | None
    contacts: list[ContactOut] = Field(description="c1 and c2; the jaws close from c1 to c2")
    center: Vec3 = Field(description="midpoint of the contacts, metres, mesh frame")
    axis: Vec3 = Field(description="unit closing direction, from c1 to c2")
    width: float = Field(description="jaw width at the contacts, |c2 - c1|, metres")
    pose: list[Annotated[list[float], Field(min_length=4, max_length=4)]] = Field(
        min_length=4, max_length=4, description="4x4 gripper pose. " + POSE_CONVENTION
    )
    robustness: float | None = Field(description=ROBUSTNESS_DESCRIPTION)
    confidence: float | None = Field(
        default=None,
        description="transferred grasps: predicted probability that the transfer works "
        "(force closure, at least half the source's robustness); null for originals",
    )
    created_at: datetime
    labels: list[str] | None = Field(default=None, description="label names it carries")


class TransferOut(BaseModel):
    id: int
    source_grasp_id: int
    result_grasp_id: int | None
    target_mesh_id: int
    source_segment_id: int | None
    target_segment_id: int | None
    method: str
    contacts: str
    transform: list[list[float]] | None = Field(description="4x4, source mesh -> target mesh")
    lcp: float | None
    rms: float | None
    path: str
    status: Literal["succeeded", "failed"]
    reason: str | None
    repaired: bool
    fallback: str | None = Field(
        default=None,
        description=(
            "what served a mesh the source grasp's cluster did not reach: 'full' = the "
            "whole-mesh transfer (target_segment_id null); null = the paper's segment method"
        ),
    )
    seconds: float | None
    created_at: datetime


class ProvenanceStep(BaseModel):
    grasp: GraspOut
    transfer: TransferOut
    depth: int | None = None


class Provenance(BaseModel):
    up: list[ProvenanceStep] = Field(description="parent, grandparent, ... to the original")
    down: list[ProvenanceStep] = Field(description="every grasp transferred from this one")


class GraspDetail(GraspOut):
    provenance: Provenance | None = None


class GraspsCreated(BaseModel):
    grasps: list[GraspOut]
    job: JobOut | None = None


class LabelCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    name: LabelName = _LABEL_NAME


class LabelCreated(LabelOut):
    propagated: int = Field(description="grasps that now carry it through propagation")


# --------------------------------------------------------------------------- health


class HealthOut(BaseModel):
    status: Literal["ok"]


class ReadyOut(BaseModel):
    status: Literal["ready"]
    database: str = Field(description="the database backend, e.g. sqlite or postgresql")
    schema_revision: str = Field(alias="schema", description="the Alembic revision at head")
