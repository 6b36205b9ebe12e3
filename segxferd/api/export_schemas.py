"""Response bodies of the export and import routes (plain pydantic, like
:mod:`segxferd.api.schemas`, so the client imports them without FastAPI)."""

from __future__ import annotations

from pydantic import BaseModel, Field

from segxferd.api.schemas import CategoryOut, JobOut

__all__ = ["CategoryImported", "GraspsImported"]


class CategoryImported(BaseModel):
    """A category re-created from a JSON Lines export; ``jobs``: its segmentation."""

    category: CategoryOut
    mesh_ids: list[int]
    grasps: int = Field(description="grasps re-created, with their lineage")
    transfers: int = Field(description="transfer rows re-created (successes and failures)")
    labels: int = Field(description="direct task labels re-created (their copies follow)")
    cluster_labels_skipped: int = Field(
        description="affordance labels on clusters that cannot be restored (the file "
        "lacks the meshes' segment clusters)"
    )
    cluster_labels_pending: int = Field(
        default=0,
        description="affordance labels the queued segmentation puts back on their "
        "clusters when it reproduces the exported one (its result says how many)",
    )
    transfers_merged: int = Field(
        description="transfers whose (source, target mesh, method) repeats an earlier "
        "one's once segment ids are gone; not stored"
    )
    jobs: list[JobOut]


class GraspsImported(BaseModel):
    """Grasps imported onto a mesh from an ACRONYM-style HDF5 file (kind ``imported``)."""

    mesh_id: int
    grasp_ids: list[int]
    read: int = Field(description="transforms in the file")
    unsuccessful: int = Field(description="left out by grasps/qualities/flex/object_in_gripper = 0")
    skipped: dict[str, int] = Field(
        description="poses whose jaws did not close on the mesh, per reason field"
    )
    tcp_offset: float = Field(description="metres moved along each pose's z axis")
    scale_factor: float = Field(description="mesh.scale / object/scale applied to positions")
    jobs: list[JobOut] = Field(description="propagate_grasps jobs, when asked for")
