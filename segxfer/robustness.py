"""Robustness of parallel-jaw grasps: probability of force closure under uncertainty.

The model is that of Dex-Net 1.0 (J. Mahler et al., "Dex-Net 1.0: A Cloud-Based
Network of 3D Objects for Robust Grasp Planning Using a Multi-Armed Bandit Model
with Correlated Rewards", ICRA 2016). The CASE 2017 paper scores its transferred
grasps with it (Section VII, 50 samples per grasp). The robustness of a grasp
``g = (center, axis)`` is

    R(g) = P(force closure | object pose, gripper pose and friction are uncertain),

estimated by Monte Carlo over ``RobustnessParams.n_samples`` draws of

* an object pose perturbation: a rotation by a rotation vector with independent
  ``N(0, object_rotation_sigma**2)`` components (radians) about the mesh's
  ``mesh.centroid`` (trimesh's area-weighted mean of the face centroids), then a
  translation with independent ``N(0, object_translation_sigma**2)`` components
  (metres);
* an independent gripper pose perturbation with the same model: the axis is
  rotated about the grasp center by ``N(0, gripper_rotation_sigma**2)``
  rotation-vector components, and the center is translated by
  ``N(0, gripper_translation_sigma**2)`` per axis;
* a friction coefficient ``mu ~ N(friction_mean, friction_sigma**2)``, clipped at 0.

In every sample the jaws are *closed again* (:func:`segxfer.jaws.close_jaws`) along
the perturbed axis on the perturbed object, and force closure is judged on the
contacts and face normals found there, never on the nominal contacts. A sample
whose jaws do not close (any :data:`~segxfer.jaws.JAW_FAILURES` code but 0) counts
as not in force closure.

Standard deviations, not variances
----------------------------------
**Every ``*_sigma`` of :class:`RobustnessParams` is a standard deviation.** Dex-Net's
code squares its pose sigmas, but passes its friction figure
(``sigma_friction_coef``) straight to ``scipy.stats.multivariate_normal`` as the
*covariance* (``dexnet.grasping.random_variables.ParamsGaussianRV``), so a
Dex-Net configuration's friction "sigma" is really a variance. We do not do that:
to reproduce a Dex-Net configuration with friction figure ``v``, pass
``friction_sigma = sqrt(v)``.

Reproducibility and common random numbers
-----------------------------------------
The result depends only on the inputs and ``seed`` (an integer, or a
:class:`numpy.random.Generator`, whose state it then consumes). One set of
``n_samples`` perturbations is drawn per call and shared by all grasps of the
call (common random numbers): the estimate for one grasp is therefore the same
whether it is scored alone or in a batch, in any order, with the same seed, and
differences between grasps are not blurred by independent sampling noise. Each
grasp's estimate is still an average of ``n_samples`` independent draws.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from segxfer._validation import as_points, check_seed
from segxfer.errors import ParameterError
from segxfer.grasp import Grasp, GripperSpec
from segxfer.jaws import close_jaws

__all__ = [
    "ANGLE_ATOL",
    "RobustnessParams",
    "force_closure",
    "grasp_robustness",
    "nominal_force_closure",
    "robustness",
]

log = logging.getLogger(__name__)

#: Angular tolerance (radians) added to the friction-cone half-angle ``atan(mu)``
#: in :func:`force_closure`. It lets an exactly antipodal pair pass with ``mu <= 0``
#: despite rounding in the normals (and makes the cone boundary inclusive).
ANGLE_ATOL = 1e-9


# ----------------------------------------------------------------- force closure


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(...,) float64 angle between (..., 3) vectors; accurate near 0 and pi."""
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.einsum("...i,...i->...", u, v))


def force_closure(points: Any, normals: Any, mu: Any) -> np.ndarray:
    """Two-contact force closure with Coulomb friction (point contacts, vectorized).

    The pair is in force closure when the line between the contacts lies inside
    both friction cones: with ``d = (p2 - p1) / |p2 - p1|``, the angle between
    ``d`` and the inward normal ``-n1`` and the angle between ``-d`` and ``-n2``
    are both ``<= atan(mu) + ANGLE_ATOL``. With ``mu <= 0`` only an (to
    :data:`ANGLE_ATOL`) exactly antipodal pair passes.

    Parameters
    ----------
    points : (..., 2, 3) float64
        Contact points ``p1, p2``.
    normals : (..., 2, 3) float64
        *Outward* surface normals at the contacts (any positive length).
    mu : float or (...,) float64
        Friction coefficient, broadcast against the batch shape ``...``.

    Returns
    -------
    (...,) bool
        False wherever an input is NaN (no contact), the contacts coincide or a
        normal is zero.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim < 2 or p.shape[-2:] != (2, 3):
        raise ParameterError(f"points must have shape (..., 2, 3), got {p.shape}")
    if n.shape != p.shape:
        raise ParameterError(f"normals must have the shape of points {p.shape}, got {n.shape}")
    batch = p.shape[:-2]
    try:
        m = np.broadcast_to(np.asarray(mu, dtype=np.float64), batch)
    except ValueError:
        raise ParameterError(
            f"mu of shape {np.shape(mu)} does not broadcast to the batch shape {batch}"
        ) from None
    d = p[..., 1, :] - p[..., 0, :]
    with np.errstate(invalid="ignore"):
        half = np.arctan(np.clip(m, 0.0, None)) + ANGLE_ATOL  # NaN mu stays NaN -> False
        inside = (_angle(d, -n[..., 0, :]) <= half) & (_angle(-d, -n[..., 1, :]) <= half)
        nonzero = (
            (np.linalg.norm(d, axis=-1) > 0)
            & (np.linalg.norm(n[..., 0, :], axis=-1) > 0)
            & (np.linalg.norm(n[..., 1, :], axis=-1) > 0)
        )
    return inside & nonzero


# -------------------------------------------------------------------- parameters


def _check_real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ParameterError(f"RobustnessParams.{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"RobustnessParams.{name} must be finite, got {value!r}")
    if value < 0:
        raise ParameterError(f"RobustnessParams.{name} must be >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class RobustnessParams:
    """Uncertainty model of :func:`robustness` (metres, radians).

    **All sigmas are standard deviations** (Dex-Net passes its friction figure as
    a variance; see the module docstring). Zero sigmas switch a perturbation off.

    Parameters
    ----------
    n_samples : int
        Monte Carlo samples per grasp, ``>= 1`` (the paper: 50).
    object_translation_sigma, gripper_translation_sigma : float
        Per-axis standard deviation of the translation, metres, ``>= 0``.
    object_rotation_sigma, gripper_rotation_sigma : float
        Per-component standard deviation of the rotation vector, radians, ``>= 0``.
    friction_mean : float
        Mean friction coefficient, ``>= 0``.
    friction_sigma : float
        Standard deviation of the friction coefficient, ``>= 0``; samples are
        clipped at 0.

    Raises
    ------
    ParameterError
        Naming the field (``"RobustnessParams.n_samples must be ..."``): not a
        number (or not an integer), not finite, or out of range.
    """

    n_samples: int = 50
    object_translation_sigma: float = 0.005
    object_rotation_sigma: float = 0.1
    gripper_translation_sigma: float = 0.005
    gripper_rotation_sigma: float = 0.1
    friction_mean: float = 0.5
    friction_sigma: float = 0.1

    def __post_init__(self) -> None:
        n = self.n_samples
        if isinstance(n, bool) or not isinstance(n, Integral):
            raise ParameterError(f"RobustnessParams.n_samples must be an integer, got {n!r}")
        if n < 1:
            raise ParameterError(f"RobustnessParams.n_samples must be >= 1, got {n!r}")
        object.__setattr__(self, "n_samples", int(n))
        for name in (
            "object_translation_sigma",
            "object_rotation_sigma",
            "gripper_translation_sigma",
            "gripper_rotation_sigma",
            "friction_mean",
            "friction_sigma",
        ):
            object.__setattr__(self, name, _check_real(name, getattr(self, name)))


# -------------------------------------------------------------------- robustness


def _params(params: Any) -> RobustnessParams:
    if params is None:
        return RobustnessParams()
    if not isinstance(params, RobustnessParams):
        raise ParameterError(f"params must be a RobustnessParams, got {type(params).__name__}")
    return params


def robustness(
    mesh: trimesh.Trimesh,
    centers: Any,
    axes: Any,
    gripper: GripperSpec,
    params: RobustnessParams | None = None,
    seed: int | np.random.Generator = 0,
    watertight: bool | None = None,
) -> np.ndarray:
    """Monte Carlo probability of force closure of many grasps (Dex-Net 1.0 model).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The object, outward-wound faces (as :func:`~segxfer.jaws.close_jaws`).
    centers : (n, 3) float64
        Grasp centers (midpoints of the jaws' start positions), metres.
    axes : (n, 3) float64
        Closing directions (jaw 1 on the ``-axis`` side); normalised here; a zero
        row never closes (R = 0).
    gripper : GripperSpec
        Its ``max_opening`` and ``min_opening`` are used.
    params : RobustnessParams, optional
        Uncertainty model; defaults to ``RobustnessParams()``.
    seed : int or numpy.random.Generator
        Seed of the perturbations; the result depends only on the inputs and it.
    watertight : bool, optional
        ``mesh.is_watertight``, when known (see :func:`~segxfer.jaws.close_jaws`).

    Returns
    -------
    (n,) float64
        Fraction of the ``params.n_samples`` samples in force closure, in [0, 1].
        The same perturbations are used for every grasp of the call (see the
        module docstring), so a grasp gets the same value alone or in a batch.
    """
    params = _params(params)
    if not isinstance(gripper, GripperSpec):
        raise ParameterError(f"gripper must be a GripperSpec, got {type(gripper).__name__}")
    c = as_points(centers, "centers", single=True)
    a = as_points(axes, "axes", single=True)
    if len(c) != len(a):
        raise ParameterError(f"centers and axes differ in length: {len(c)} vs {len(a)}")
    rng = check_seed(seed)
    s = params.n_samples
    # One fixed draw layout, whatever the sigmas, so switching one perturbation off
    # leaves the others' samples unchanged.
    z = rng.standard_normal((s, 13))
    if len(c) == 0:
        return np.zeros(0, dtype=np.float64)
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    a = np.divide(a, norm, out=np.zeros_like(a), where=norm > 1e-12)

    rot_obj = Rotation.from_rotvec(params.object_rotation_sigma * z[:, 0:3]).as_matrix()
    t_obj = params.object_translation_sigma * z[:, 3:6]
    rot_grip = Rotation.from_rotvec(params.gripper_rotation_sigma * z[:, 6:9]).as_matrix()
    t_grip = params.gripper_translation_sigma * z[:, 9:12]
    mu = np.clip(params.friction_mean + params.friction_sigma * z[:, 12], 0.0, None)

    # Perturbed gripper line (world frame), (n, s, 3): axis rotated about the center,
    # then the center translated.
    center_w = c[:, None, :] + t_grip[None]
    axis_w = np.einsum("sij,nj->nsi", rot_grip, a)
    # The perturbed object is T(x) = R (x - o) + o + t, o = mesh.centroid. Instead of
    # moving the mesh once per sample we move the gripper line by T^-1 into the mesh
    # frame: y -> R^T (y - o - t) + o, v -> R^T v. Closing the jaws commutes with a
    # rigid motion of line and mesh together, so the contacts found are T^-1 of those
    # on the moved mesh; and force closure depends only on the contacts' relative
    # geometry (angles between the contact line and the normals), which a common
    # rigid motion preserves, so it is judged in the mesh frame directly, without
    # mapping points or normals back.
    origin = np.asarray(mesh.centroid, dtype=np.float64)
    center_m = np.einsum("sji,nsj->nsi", rot_obj, center_w - origin - t_obj[None]) + origin
    axis_m = np.einsum("sji,nsj->nsi", rot_obj, axis_w)

    n = len(c)
    jaws = close_jaws(
        mesh,
        center_m.reshape(-1, 3),
        axis_m.reshape(-1, 3),
        gripper.max_opening,
        gripper.min_opening,
        watertight=watertight,
    )
    mu_lines = np.broadcast_to(mu, (n, s)).reshape(-1)
    closed = jaws.ok & force_closure(jaws.points, jaws.normals, mu_lines)
    r = closed.reshape(n, s).mean(axis=1)
    log.debug(
        "robustness: %d grasps x %d samples, %d of %d lines closed, mean R %.3f",
        n,
        s,
        int(jaws.ok.sum()),
        n * s,
        float(r.mean()),
    )
    return r


def _grasps(grasps: Any) -> list[Grasp]:
    out = list(grasps)
    for i, g in enumerate(out):
        if not isinstance(g, Grasp):
            raise ParameterError(f"grasps[{i}] must be a Grasp, got {type(g).__name__}")
    return out


def grasp_robustness(
    mesh: trimesh.Trimesh,
    grasps: Sequence[Grasp],
    gripper: GripperSpec,
    params: RobustnessParams | None = None,
    seed: int | np.random.Generator = 0,
    watertight: bool | None = None,
) -> np.ndarray:
    """:func:`robustness` of grasps, at their centers along their axes (c1 -> c2)
    (``watertight``: ``mesh.is_watertight`` when known).

    Returns
    -------
    (n,) float64
        One value in [0, 1] per grasp.
    """
    gs = _grasps(grasps)
    centers = np.array([g.center for g in gs], dtype=np.float64).reshape(-1, 3)
    axes = np.array([g.axis for g in gs], dtype=np.float64).reshape(-1, 3)
    return robustness(mesh, centers, axes, gripper, params, seed, watertight=watertight)


def nominal_force_closure(
    mesh: trimesh.Trimesh,
    grasps: Sequence[Grasp],
    params: RobustnessParams | None = None,
) -> np.ndarray:
    """Force closure of the grasps' own contacts, without perturbation.

    Uses the contact points, the outward face normals ``mesh.face_normals`` of the
    contacts' faces, and ``mu = params.friction_mean``.

    Returns
    -------
    (n,) bool
    """
    params = _params(params)
    gs = _grasps(grasps)
    faces = np.array([[g.c1.face, g.c2.face] for g in gs], dtype=np.int64).reshape(-1, 2)
    if faces.size and faces.max() >= len(mesh.faces):
        raise ParameterError(f"grasp contact faces must lie in 0..{len(mesh.faces) - 1}")
    points = np.array([[g.c1.point, g.c2.point] for g in gs], dtype=np.float64).reshape(-1, 2, 3)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[faces]
    return force_closure(points, normals, params.friction_mean)
