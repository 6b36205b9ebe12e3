"""The ``sample_grasps`` job: antipodal grasps on one mesh, optionally propagated.

Payload ``{"mesh_id": int, "n": int (1..1000), "seed": int, "propagate": bool,
"replan": bool}`` (``seed`` defaults to the category's, ``propagate`` and ``replan``
to false; a ``category_id`` key, as the API sends, is checked against the mesh's).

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

import numpy as np
import trimesh
from sqlalchemy.orm import Session, sessionmaker

from segxfer.robustness import grasp_robustness
from segxfer.sampling import sample_antipodal_grasps
from segxferd.settings import Settings
from segxferd.store.db import session_scope
from segxferd.store.grasps import (
    CategoryParamsError,
    GraspInputError,
    add_grasps,
    delete_job_grasps,
    grasp_from_spec,
    grasp_params,
)
from segxferd.store.models import GraspKind
from segxferd.store.repo import MeshNotFoundError, get_mesh, mesh_geometry
from segxferd.workers.propagate import check_category_ready, propagate, seeded
from segxferd.workers.queue import JobContext, PermanentJobError

__all__ = ["KIND", "MAX_SAMPLES", "sample_grasps"]

log = logging.getLogger(__name__)

#: The job kind.
KIND = "sample_grasps"
#: Most grasps one job may sample.
MAX_SAMPLES = 1000

_SAMPLE_R = 4  # seed tag of the samples' robustness


def _int(payload: dict[str, Any], key: str, default: int | None = None) -> int:
    value = payload.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise PermanentJobError(f"payload needs an integer {key!r}, got {value!r}")
    return value


def _bool(payload: dict[str, Any], key: str) -> bool:
    value = payload.get(key, False)
    if not isinstance(value, bool):
        raise PermanentJobError(f"payload {key!r} must be a boolean, got {value!r}")
    return value


def sample_grasps(
    ctx: JobContext, factory: sessionmaker[Session], settings: Settings | None = None
) -> dict[str, Any]:
    """The ``sample_grasps`` handler (see the module notes).

    Raises
    ------
    PermanentJobError
        Bad payload (``n`` outside 1..1000, wrong types), unknown mesh, bad category
        parameters, or ``propagate`` on a category whose segmentation failed.
    CategoryNotReadyError
        ``propagate`` while the category is still being segmented (retried).
    """
    payload = dict(ctx.payload)
    mesh_id = _int(payload, "mesh_id")
    n = _int(payload, "n")
    if not 1 <= n <= MAX_SAMPLES:
        raise PermanentJobError(f"payload 'n' must be in 1..{MAX_SAMPLES}, got {n}")
    do_propagate = _bool(payload, "propagate")
    replan = _bool(payload, "replan")

    with factory() as session:
        try:
            mesh = get_mesh(session, mesh_id)
        except MeshNotFoundError as exc:
            raise PermanentJobError(str(exc)) from exc
        category = mesh.category
        if "category_id" in payload and _int(payload, "category_id") != category.id:
            raise PermanentJobError(
                f"payload category_id {payload['category_id']} is not mesh {mesh_id}'s "
                f"category {category.id}"
            )
        if do_propagate:
            check_category_ready(category, f"sampling and propagating grasps on mesh {mesh_id}")
        try:
            params = grasp_params(category.params)
        except CategoryParamsError as exc:
            raise PermanentJobError(f"category {category.id}: {exc}") from exc
        vertices, faces = mesh_geometry(mesh)
    seed = _int(payload, "seed", params.seed)
    if seed < 0:
        raise PermanentJobError(f"payload 'seed' must be >= 0, got {seed}")

    # Geometry, outside any transaction.
    ctx.progress(0.0, f"sampling {n} grasps on mesh {mesh_id}")
    tm = trimesh.Trimesh(vertices, faces, process=False)
    sampled = sample_antipodal_grasps(
        tm,
        n,
        params.gripper,
        params.sampler,
        seed=np.random.default_rng(np.random.SeedSequence([seed, mesh_id])),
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
        try:
            mesh = get_mesh(session, mesh_id)
        except MeshNotFoundError as exc:
            raise PermanentJobError(str(exc)) from exc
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
