"""The ``sample_grasps`` job: antipodal grasps on one mesh, optionally propagated.

Payload :class:`~segxferd.store.jobs.SampleGrasps` (``mesh_id``, ``n`` in 1..1000,
``seed`` default the category's, ``propagate``, ``replan``; ``category_id``, as the
API sends, checked against the mesh's).

Samples up to ``n`` grasps with :func:`segxfer.sampling.sample_antipodal_grasps`
(the category's ``sampler`` and ``gripper`` parameters, seeded by ``seed`` and the mesh
id) on :func:`~segxferd.store.repo.mesh_geometry`, scores their robustness, and stores
them, in one transaction, as ``sampled`` grasps owned by the job (``job_id``). A
re-run of the job first deletes the grasps it owns — with their transfers, the
grasps transferred from them and their labels, all by ``ON DELETE CASCADE`` — so it
replaces rather than adds. With ``propagate``, the new grasps are then propagated in
the same job (:func:`segxferd.workers.propagate.propagate`, its own transaction,
after the samples are committed).

Returns ``{"mesh_id", "requested", "sampled", "replaced", "propagation"}``
(``propagation`` None without ``propagate``).
"""

from __future__ import annotations

import logging
from typing import Any

import trimesh
from sqlalchemy.orm import Session, sessionmaker

from segxfer.robustness import grasp_robustness
from segxfer.sampling import sample_antipodal_grasps
from segxferd.errors import GraspInputError
from segxferd.settings import Settings
from segxferd.store.db import session_scope
from segxferd.store.grasps import (
    add_grasps,
    delete_job_grasps,
    grasp_from_spec,
)
from segxferd.store.jobs import SampleGrasps
from segxferd.store.models import GraspKind
from segxferd.store.params import params_of, seeded
from segxferd.store.repo import get_mesh, mesh_geometry
from segxferd.store.workflows import ensure_ready
from segxferd.workers.propagate import propagate
from segxferd.workers.queue import JobContext, PermanentJobError

__all__ = ["sample_grasps"]

log = logging.getLogger(__name__)


_SAMPLE_R = 4  # seed tag of the samples' robustness


def sample_grasps(
    ctx: JobContext,
    payload: SampleGrasps,
    factory: sessionmaker[Session],
    settings: Settings | None = None,
) -> dict[str, Any]:
    """The ``sample_grasps`` handler (see the module notes).

    Raises
    ------
    PermanentJobError
        Unknown mesh, a payload ``category_id`` that is not the mesh's, bad category
        parameters, or ``propagate`` on a category whose segmentation failed.
    CategoryNotReadyError
        ``propagate`` while the category is still being segmented (retried).
    """
    mesh_id, n = payload.mesh_id, payload.n
    do_propagate, replan = payload.propagate, payload.replan

    with factory() as session:
        mesh = get_mesh(session, mesh_id)
        category = mesh.category
        if payload.category_id is not None and payload.category_id != category.id:
            raise PermanentJobError(
                f"payload category_id {payload.category_id} is not mesh {mesh_id}'s "
                f"category {category.id}"
            )
        if do_propagate:
            ensure_ready(category, f"sampling and propagating grasps on mesh {mesh_id}")
        params = params_of(category)
        vertices, faces = mesh_geometry(mesh)
    seed = params.seed if payload.seed is None else payload.seed

    # Geometry, outside any transaction.
    ctx.progress(0.0, f"sampling {n} grasps on mesh {mesh_id}")
    tm = trimesh.Trimesh(vertices, faces, process=False)
    sampled = sample_antipodal_grasps(
        tm,
        n,
        params.gripper,
        params.sampler,
        seed=seeded(seed, mesh_id),
    )
    specs, grasps = [], []
    for g in sampled.grasps:
        spec = {
            "contacts": [
                {"face": c.face, "barycentric": c.barycentric.tolist()} for c in (g.c1, g.c2)
            ]
        }
        try:  # the check add_grasps repeats; a sample that fails it is dropped, not fatal
            grasp_from_spec(spec, vertices, faces, params.gripper)
        except GraspInputError as exc:
            log.warning("mesh %d: dropping a sampled grasp: %s", mesh_id, exc)
            continue
        specs.append(spec)
        grasps.append(g)
    r = grasp_robustness(
        tm, grasps, params.gripper, params.robustness, seed=seeded(seed, _SAMPLE_R, mesh_id)
    )
    ctx.progress(0.2, f"storing {len(specs)} sampled grasps")

    with session_scope(factory) as session:
        mesh = get_mesh(session, mesh_id)
        replaced = delete_job_grasps(session, ctx.job_id)
        rows = add_grasps(
            session, mesh, specs, GraspKind.SAMPLED, gripper=params.gripper, job_id=ctx.job_id
        )
        for row, value in zip(rows, r, strict=True):
            row.robustness = float(value)
        session.flush()
        ids = [row.id for row in rows]
    result: dict[str, Any] = {
        "mesh_id": mesh_id,
        "requested": n,
        "sampled": len(ids),
        "replaced": replaced,
        "propagation": None,
    }
    if do_propagate and ids:

        def scaled(fraction: float, message: str) -> None:
            ctx.progress(0.25 + 0.75 * fraction, message)

        result["propagation"] = propagate(factory, ids, replan, settings, progress=scaled)
    log.info("mesh %d: sample_grasps job %d: %s", mesh_id, ctx.job_id, result)
    return result
