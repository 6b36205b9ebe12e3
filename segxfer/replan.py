"""Local re-planning of a transferred grasp (the paper's future work, Section VIII).

A transferred grasp lands where the source grasp's contacts map, which on a
different object is close to, but rarely at, the most robust spot. The
re-planner searches a small neighbourhood of it: ``n_candidates`` lines whose
center lies within ``radius`` of the grasp's center and whose axis lies within
``max_angle`` of its axis (both drawn uniformly, seeded), re-closes the jaws on the
mesh for each (:func:`segxfer.jaws.close_jaws`), keeps those whose two contacts
still touch the grasp's segment, and scores all of them and the original with
the same Monte Carlo robustness (:func:`segxfer.robustness.robustness`, one
batched call). The best candidate is then compared with the original on *fresh*
samples (the maximum of many noisy estimates is biased upwards) and replaces it
only if it still scores higher; the reported R before and after are those fresh
estimates, so R never decreases.

Cost is bounded: ``(n_candidates + 3) * RobustnessParams.n_samples`` jaw closings.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import trimesh

from segxfer._validation import check_seed
from segxfer.errors import ParameterError
from segxfer.grasp import Contact, Grasp, GraspError, GripperSpec
from segxfer.jaws import close_jaws, lines_near
from segxfer.robustness import RobustnessParams, robustness

__all__ = ["ReplanParams", "ReplanResult", "replan_grasp"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplanParams:
    """Neighbourhood searched by :func:`replan_grasp`.

    Attributes
    ----------
    radius : float
        Largest center displacement, metres.
    max_angle : float
        Largest axis rotation, radians.
    n_candidates : int
        Lines tried besides the original.
    """

    radius: float = 0.01
    max_angle: float = np.radians(20.0)
    n_candidates: int = 48

    def __post_init__(self) -> None:
        if not (np.isfinite(self.radius) and self.radius >= 0):
            raise ParameterError(f"ReplanParams.radius must be >= 0 metres, got {self.radius!r}")
        if not (np.isfinite(self.max_angle) and 0 <= self.max_angle <= np.pi / 2):
            raise ParameterError(
                f"ReplanParams.max_angle must be in [0, pi/2] radians, got {self.max_angle!r}"
            )
        if not (isinstance(self.n_candidates, (int, np.integer)) and self.n_candidates >= 0):
            raise ParameterError(
                f"ReplanParams.n_candidates must be an integer >= 0, got {self.n_candidates!r}"
            )


@dataclass(frozen=True)
class ReplanResult:
    """Outcome of :func:`replan_grasp`.

    Attributes
    ----------
    grasp : Grasp
        The most robust grasp found (the original when nothing beat it).
    robustness_before, robustness_after : float
        R of the original and of ``grasp``, on samples independent of the search.
    candidates : int
        Candidate lines whose jaws closed on the segment (the original excluded).
    improved : bool
    """

    grasp: Grasp
    robustness_before: float
    robustness_after: float
    candidates: int

    @property
    def improved(self) -> bool:
        return self.robustness_after > self.robustness_before


def replan_grasp(
    mesh: trimesh.Trimesh,
    grasp: Grasp,
    gripper: GripperSpec,
    segment_faces: np.ndarray | None = None,
    params: ReplanParams | None = None,
    robustness_params: RobustnessParams | None = None,
    seed: int | np.random.Generator = 0,
) -> ReplanResult:
    """The most robust grasp near ``grasp`` whose contacts stay on its segment.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The target object (faces indexed like ``grasp``'s contacts).
    grasp : Grasp
    gripper : GripperSpec
    segment_faces : (f,) int64, optional
        Faces of the segment both contacts must touch (default: any face).
    params : ReplanParams, optional
    robustness_params : RobustnessParams, optional
    seed : int or numpy.random.Generator
        Seeds the candidate lines and the robustness samples.

    Returns
    -------
    ReplanResult
    """
    params = params or ReplanParams()
    rng = check_seed(seed)
    center, axis = (
        np.asarray(grasp.center, dtype=np.float64),
        np.asarray(grasp.axis, dtype=np.float64),
    )
    k = params.n_candidates
    near_c, near_a = lines_near(center, axis, params.radius, params.max_angle, k, rng)
    centers = np.vstack([center, near_c])
    axes = np.vstack([axis, near_a])
    jaws = close_jaws(mesh, centers, axes, gripper.max_opening, gripper.min_opening)
    keep = jaws.ok.copy()
    keep[0] = True  # the original is always a candidate
    if segment_faces is not None:
        on = np.zeros(len(mesh.faces), dtype=bool)
        on[np.asarray(segment_faces, dtype=np.int64)] = True
        keep[1:] &= on[np.maximum(jaws.faces[1:], 0)].all(axis=1)
    idx = np.flatnonzero(keep)
    select_seed, recheck_seed = (int(x) for x in rng.integers(2**63 - 1, size=2))
    r = robustness(mesh, centers[idx], axes[idx], gripper, robustness_params, seed=select_seed)
    best = int(np.argmax(r))  # ties keep the earliest: the original first
    # The maximum of many noisy estimates is biased upwards: judge the winner
    # against the original on fresh samples, and keep it only if it still wins.
    pick = [0] if best == 0 else [0, int(idx[best])]
    fresh = robustness(
        mesh, centers[pick], axes[pick], gripper, robustness_params, seed=recheck_seed
    )
    before = float(fresh[0])
    if best == 0 or fresh[1] <= before:
        return ReplanResult(grasp, before, before, len(idx) - 1)
    i = pick[1]
    try:
        chosen = Grasp(
            Contact.on_face(mesh.vertices, mesh.faces, int(jaws.faces[i, 0]), jaws.points[i, 0]),
            Contact.on_face(mesh.vertices, mesh.faces, int(jaws.faces[i, 1]), jaws.points[i, 1]),
        )
    except GraspError as exc:  # numerically degenerate contact: keep the original
        log.debug("replan: candidate %d rejected: %s", i, exc)
        return ReplanResult(grasp, before, before, len(idx) - 1)
    return ReplanResult(chosen, before, float(fresh[1]), len(idx) - 1)
