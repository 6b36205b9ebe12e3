"""Grasp helpers shared by the service tests that need a real grasp on a segmented mug."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from segxferd.store.models import Mesh, Segmentation

__all__ = ["handle_spec"]


def handle_spec(session: Session, mesh_id: int) -> dict:
    """A center+axis spec across the handle of a segmented synthetic mug: the jaws
    squeeze the handle's thickness (metres, the mesh's scaled coordinates)."""
    mesh = session.get(Mesh, mesh_id)
    seg = session.scalars(select(Segmentation).where(Segmentation.mesh_id == mesh_id)).one()
    v = mesh.vertices * mesh.scale
    centres = v[mesh.faces].mean(axis=1)
    # The handle is the segment farther out along +x.
    handle = max(range(len(seg.segments)), key=lambda j: centres[seg.labels == j, 0].mean())
    pts = centres[seg.labels == handle]
    x = pts[:, 0].max() - 0.002
    z = pts[pts[:, 0] > x - 0.004, 2].mean()
    return {"center": [float(x), 0.0, float(z)], "axis": [0.0, 1.0, 0.0]}
