"""Grasp transfer between matching segments, or whole meshes (paper Section VI).

For a grasp with contacts ``c1, c2`` on source segment S and a target segment S'
(aligned by :mod:`segxfer.alignment`):

1. the contacts, kept as barycentric coordinates on their source triangles, are
   mapped through the alignment (an affine map, so re-applying barycentrics to
   mapped triangles and mapping the points agree) into target coordinates;
2. the line through the mapped contacts is intersected with the target segment
   (trimesh rays; embreex makes them fast), giving every crossing along it;
3. the two target contacts are the crossings nearest to each mapped contact such
   that the first is where the line enters the surface and the second where it
   leaves it, in the order of the line — the jaws then hold material between
   them. No such pair: ``no_intersection``;
4. each contact is re-expressed by its barycentric coordinates on the hit
   triangle and re-applied to the original target triangle; the width must fit
   the gripper (``too_wide`` / ``too_narrow``).

That is ``contacts="segment"`` (the default, the paper's rule). With
``contacts="jaws"`` steps 2–3 are what a gripper does instead: its jaws close
along the mapped line on the *whole* target mesh (:func:`segxfer.jaws.close_jaws`),
centred on the material the line crosses nearest the mapped contacts (the
entering/leaving crossing pair of step 3, on the whole mesh; the mapped
midpoint when there is none); the grasp counts when they close
(else ``no_intersection`` / ``too_wide``) and at least one contact touches the
target segment (else ``missed_segment``). A segment whose boundary runs across
the grasp (a rim split from the body on one mesh, not on another) then still
gets a grasp, which the segment-only rule refuses.

``method="segment"`` aligns segments (the paper's method); ``method="full"``
aligns whole meshes (the paper's non-segmenting baseline) with the same steps.
Every result records its provenance: source grasp, meshes, segments, the
alignment transform and score, the alignment path and a failure reason.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh
from joblib import Parallel, delayed

from segxfer._validation import check_int_seed
from segxfer.alignment import (
    Alignment,
    AlignmentParams,
    SegmentCloud,
    align_clouds,
    segment_cloud,
    whitening_of_surface,
)
from segxfer.errors import ParameterError
from segxfer.grasp import (
    Contact,
    Grasp,
    GraspError,
    GripperSpec,
    barycentric_of,
    contacts_from_barycentric,
)
from segxfer.jaws import JAW_FAILURES, close_jaws, lines_near
from segxfer.mesh import is_watertight
from segxfer.representatives import (
    ALIGNMENT_PAIRS,
    DEFAULT_COMPOSE_MIN_LCP,
    DEFAULT_REPRESENTATIVES,
    composed_alignment,
    medoids,
    representative_pairs,
)
from segxfer.robustness import force_closure

__all__ = [
    "CONTACT_RULES",
    "FAILURE_REASONS",
    "FALLBACKS",
    "METHODS",
    "GraspTransferer",
    "TransferMesh",
    "TransferResult",
]

log = logging.getLogger(__name__)

METHODS = ("segment", "full")

#: How target contacts are chosen (``GraspTransferer(contacts=...)``).
CONTACT_RULES = ("segment", "jaws")
#: How many of a jaws transfer's contacts must touch the target segment
#: (``GraspTransferer(on_segment=...)``).
ON_SEGMENT_RULES = ("one", "as_source")

#: What a segment-method transfer falls back to for a mesh it did not reach
#: (``GraspTransferer.transfer(..., fallback=...)``): ``"full"`` the whole mesh,
#: ``"nearest"`` first the target segment nearest in D2 descriptor, then the whole
#: mesh; None is the paper's method.
FALLBACKS = (None, "full", "nearest")

#: Why a transfer can fail.
FAILURE_REASONS = {
    "no_alignment": "no alignment of the source onto the target reached the minimum LCP score",
    "no_intersection": "the line through the mapped contacts does not enter and leave the target surface",
    "too_wide": "the transferred grasp is wider than the gripper opens",
    "too_narrow": "the transferred grasp is narrower than the gripper's minimum opening",
    "off_segment": "the source grasp's contacts are not on the source segment",
    "missed_segment": "the jaws closed on the target mesh, but neither contact is on the target segment",
    "no_force_closure": "the jaws closed, but not in force closure (the contact normals lie outside the friction cones)",
    "off_target": "the jaws closed on material farther from the mapped contacts than max_offset source widths",
    "no_segment": "the source mesh has no segmentation (needed for method='segment')",
}


@dataclass(frozen=True, eq=False)
class TransferMesh:
    """A mesh taking part in transfers.

    Attributes
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Consistently wound, outward normals.
    labels : (m,) int64 or None
        Segment of each face (needed for ``method="segment"``).
    clusters : (s,) int64 or None
        Cluster of each segment (needed to find the target segments).
    descriptors : (s, d) float64 or None
        D2 descriptor of each segment (:mod:`segxfer.d2`; needed for
        ``fallback="nearest"``).
    surface : trimesh.Trimesh or None
        The same mesh as a trimesh, when the caller already has one: its ray
        accelerator and cached properties are then shared instead of rebuilt.
    """

    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray | None = None
    clusters: np.ndarray | None = None
    surface: trimesh.Trimesh | None = None
    descriptors: np.ndarray | None = None

    def segment_faces(self, segment: int | None) -> np.ndarray:
        """(f,) int64 faces of a segment (all faces for None)."""
        if segment is None:
            return np.arange(len(self.faces))
        return np.nonzero(self.labels == segment)[0]


@dataclass(frozen=True, eq=False)
class TransferResult:
    """One attempted transfer, with its provenance.

    Attributes
    ----------
    source_grasp : Grasp
    grasp : Grasp or None
        The transferred grasp on the target mesh (None on failure).
    reason : str or None
        Failure reason, a key of :data:`FAILURE_REASONS` (None on success).
    method : str
    source_mesh, target_mesh : hashable
    source_segment, target_segment : int or None
        None for ``method="full"``.
    transform : (4, 4) float64
        Affine map from source to target coordinates found by the alignment.
    lcp, rms : float
        Alignment score (largest common point fraction, inlier RMS as a fraction
        of the target segment's RMS radius).
    path : str
        Which alignment path found it: ``"frame"``, ``"super4pcs"``, ``"composed"``
        (through a representative, ``alignment_pairs="representatives"``), ``"flip"``
        (a flip of the pair's principal frames that beat the composed maps) or ``"none"``.
    seconds : float
        Time of this transfer, the pair's alignment included when it was computed for it.
    repaired : bool
        The mapped line itself failed and the grasp is the nearest working line
        found by the repair search (``GraspTransferer(repair=...)``).
    fallback : str or None
        Set when a segment-method transfer fell back to this one
        (``transfer(..., fallback=...)``) because the target mesh had no segment
        in the source segment's cluster, or no transfer onto one worked:
        ``"nearest"`` onto the target's segment nearest in D2 descriptor,
        ``"full"`` the whole-mesh transfer.
    offset : float
        How far the target contacts lie from the mapped source contacts: the larger
        of the two distances, as a fraction of the source grasp's width (NaN on
        failure). Near 0 when the target holds material where the map puts it.
    width_ratio : float
        Target grasp width over source grasp width (NaN on failure).
    cone_angle : float
        Radians: the larger angle between a target contact's inward surface normal
        and the jaw axis there (0 = perfectly antipodal; NaN on failure). A grasp
        is in nominal force closure when it is within ``atan(mu)``.
    """

    source_grasp: Grasp
    grasp: Grasp | None
    reason: str | None
    method: str
    source_mesh: Hashable
    target_mesh: Hashable
    source_segment: int | None
    target_segment: int | None
    transform: np.ndarray
    lcp: float
    rms: float
    path: str
    seconds: float
    repaired: bool = False
    fallback: str | None = None
    offset: float = float("nan")
    width_ratio: float = float("nan")
    cone_angle: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.reason is None

    def to_dict(self) -> dict:
        return {
            "source_mesh": self.source_mesh,
            "target_mesh": self.target_mesh,
            "method": self.method,
            "source_segment": self.source_segment,
            "target_segment": self.target_segment,
            "ok": self.ok,
            "reason": self.reason,
            "source_grasp": self.source_grasp.to_dict(),
            "grasp": self.grasp.to_dict() if self.grasp is not None else None,
            "transform": self.transform.tolist(),
            "alignment": {"lcp": self.lcp, "rms": self.rms, "path": self.path},
            "seconds": self.seconds,
            "repaired": self.repaired,
            "fallback": self.fallback,
            "fit": {
                "offset": self.offset,
                "width_ratio": self.width_ratio,
                "cone_angle": self.cone_angle,
            },
        }


@dataclass(eq=False)
class _Target:
    faces: np.ndarray  # (f,) int64 global face ids of the segment
    surface: trimesh.Trimesh = field(repr=False)  # the segment alone, target coordinates


def _clear_caches(mesh: trimesh.Trimesh) -> None:
    """Free a trimesh's cached arrays and its ray accelerator's (the embree scene) now:
    the mesh and its ray, proximity and permutation helpers reference each other, so
    dropping the mesh leaves them to the cyclic garbage collector, which may run much
    later. Used again, the mesh rebuilds them, the same."""
    mesh._cache.clear()
    ray_cache = getattr(mesh.ray, "_cache", None)
    if ray_cache is not None:
        ray_cache.clear()


def _stable_seed(*parts: Hashable) -> int:
    digest = hashlib.sha256(repr(parts).encode()).digest()
    return int.from_bytes(digest[:8], "little")


class GraspTransferer:
    """Transfers grasps between the meshes of a category, caching per-pair alignments.

    Parameters
    ----------
    meshes : mapping of key -> TransferMesh
    gripper : GripperSpec
    params : AlignmentParams, optional
    n_points : int
        Surface samples per segment cloud.
    seed : int
        Seeds sampling and Super4PCS; results depend only on it.
    contacts : {"segment", "jaws"}
        How the target contacts are chosen on the mapped line (see the module
        notes): ``"segment"`` intersects it with the target segment alone,
        ``"jaws"`` closes the gripper's jaws along it on the whole target mesh
        and asks that at least one contact touch the target segment.
    repair : int
        With ``"jaws"``: when the mapped line fails, try this many lines near it
        (center within ``repair_radius`` times the target segment's RMS radius,
        axis within ``repair_angle`` radians; seeded) and keep the nearest that
        works (``TransferResult.repaired``), preferring lines whose two contacts
        are both on the target segment. 0 = off.
    closure : float or None
        Not in the paper. With ``"jaws"`` and a friction coefficient ``mu``: a
        transferred grasp must be in force closure at its own contacts
        (:func:`segxfer.robustness.force_closure`); one that is not fails
        ``no_force_closure`` and, with ``repair``, the nearest nearby line whose
        grasp is takes its place. None (default): the jaws closing is enough,
        as in the paper.
    max_offset : float or None
        Not in the paper. With ``"jaws"``: a transferred grasp whose contacts lie
        farther than this many source-grasp widths from the mapped contacts
        (:attr:`TransferResult.offset`) closed on other material than the map
        points at — a handle grasp's jaws on the cup's body — and fails
        ``off_target`` (the repair looks for a line that does not). None: no limit.
    on_segment : {"one", "as_source"}
        Not in the paper; with ``"jaws"``. How many contacts of a transferred grasp
        must touch the target segment (else ``missed_segment``; the repair looks
        for a line that does): ``"one"`` (default) at least one; ``"as_source"`` both
        when both of the source grasp's contacts are on its source segment (a handle
        grasp must hold the target's handle, not the handle and the body beside it),
        one otherwise.
    alignment_pairs : {"representatives", "all"}
        Not in the paper. Which segment pairs are registered
        (:mod:`segxfer.representatives`): ``"all"`` every pair a transfer needs, by
        itself (the paper's); ``"representatives"`` (default) only pairs with one of
        the ``representatives`` of the cluster (medoids in D2 descriptor, on distinct
        meshes, :meth:`representatives_of`), any other same-cluster pair getting the
        map composed through one, ``A_{s->t} = A_{r->t} ∘ A_{s->r}`` (each leg also
        from the inverse of the registration the other way), refined and scored like
        a registration; it is registered directly only when the composed
        map's LCP is below ``compose_min_lcp`` (the better map by cost is kept).
        Pairs across clusters (the ``"nearest"`` fallback) and whole-mesh pairs are
        always registered directly.
    representatives : int
        Representatives per cluster (default 3).
    compose_min_lcp : float
        LCP below which a composed map is replaced by a direct registration (default
        0.3, :attr:`AlignmentParams.min_lcp`'s default).
    max_cached_meshes : int or None
        Not in the paper; memory only. How many meshes keep their heavy per-mesh
        caches — segment clouds (:meth:`cloud`: samples, KD-trees and the dense
        small_gicp cloud, about 1.7 MB a segment of 2,000 points), the whole-mesh
        trimesh with its ray accelerator (:meth:`surface`) and the segment
        sub-meshes of ``contacts="segment"`` — the least recently used mesh's being
        dropped (:meth:`release`) when one more would exceed it, and rebuilt from
        the same seeds, with the same values, when needed again. None (default):
        every mesh keeps them for the transferer's life. Alignments, sizes and
        representatives are always kept (they are small).
    """

    def __init__(
        self,
        meshes: dict[Hashable, TransferMesh],
        gripper: GripperSpec | None = None,
        params: AlignmentParams | None = None,
        n_points: int = 2000,
        seed: int = 0,
        contacts: str = "segment",
        repair: int = 0,
        repair_radius: float = 0.15,
        repair_angle: float = float(np.radians(20.0)),
        closure: float | None = None,
        max_offset: float | None = None,
        alignment_pairs: str = "representatives",
        representatives: int = DEFAULT_REPRESENTATIVES,
        compose_min_lcp: float = DEFAULT_COMPOSE_MIN_LCP,
        max_cached_meshes: int | None = None,
        on_segment: str = "one",
    ):
        if max_cached_meshes is not None and (
            isinstance(max_cached_meshes, bool)
            or not (isinstance(max_cached_meshes, (int, np.integer)) and max_cached_meshes >= 1)
        ):
            raise ParameterError(
                f"max_cached_meshes must be an integer >= 1 or None, got {max_cached_meshes!r}"
            )
        self.max_cached_meshes = None if max_cached_meshes is None else int(max_cached_meshes)
        if alignment_pairs not in ALIGNMENT_PAIRS:
            raise ParameterError(
                f"alignment_pairs must be one of {ALIGNMENT_PAIRS}, got {alignment_pairs!r}"
            )
        if isinstance(representatives, bool) or not (
            isinstance(representatives, (int, np.integer)) and representatives >= 1
        ):
            raise ParameterError(
                f"representatives must be an integer >= 1, got {representatives!r}"
            )
        if isinstance(compose_min_lcp, bool) or not (
            isinstance(compose_min_lcp, (int, float)) and 0 <= compose_min_lcp <= 1
        ):
            raise ParameterError(f"compose_min_lcp must be in [0, 1], got {compose_min_lcp!r}")
        self.alignment_pairs = alignment_pairs
        self.n_representatives = int(representatives)
        self.compose_min_lcp = float(compose_min_lcp)
        if contacts not in CONTACT_RULES:
            raise ParameterError(f"contacts must be one of {CONTACT_RULES}, got {contacts!r}")
        if not (isinstance(repair, (int, np.integer)) and repair >= 0):
            raise ParameterError(f"repair must be an integer >= 0, got {repair!r}")
        if repair and contacts != "jaws":
            raise ParameterError(
                "repair needs contacts='jaws' (it re-closes the jaws on nearby lines)"
            )
        if not (repair_radius >= 0 and 0 <= repair_angle <= np.pi / 2):
            raise ParameterError(
                f"need repair_radius >= 0 and 0 <= repair_angle <= pi/2, got "
                f"{repair_radius!r}, {repair_angle!r}"
            )
        if closure is not None:
            if contacts != "jaws":
                raise ParameterError(
                    "closure needs contacts='jaws' (it checks the closed jaws' contact normals)"
                )
            if isinstance(closure, bool) or not (
                isinstance(closure, (int, float)) and 0 <= closure < 10
            ):
                raise ParameterError(
                    f"closure must be a friction coefficient in [0, 10) or None, got {closure!r}"
                )
        self.closure = None if closure is None else float(closure)
        if max_offset is not None:
            if contacts != "jaws":
                raise ParameterError("max_offset needs contacts='jaws'")
            if isinstance(max_offset, bool) or not (
                isinstance(max_offset, (int, float)) and max_offset > 0
            ):
                raise ParameterError(
                    f"max_offset must be a positive number or None, got {max_offset!r}"
                )
        self.max_offset = None if max_offset is None else float(max_offset)
        if on_segment not in ON_SEGMENT_RULES:
            raise ParameterError(
                f"on_segment must be one of {ON_SEGMENT_RULES}, got {on_segment!r}"
            )
        if on_segment != "one" and contacts != "jaws":
            raise ParameterError("on_segment='as_source' needs contacts='jaws'")
        self.on_segment = on_segment
        self.repair, self.repair_radius, self.repair_angle = (
            int(repair),
            float(repair_radius),
            float(repair_angle),
        )
        self.meshes = dict(meshes)
        self.gripper = gripper or GripperSpec()
        self.params = params or AlignmentParams()
        self.n_points = n_points
        self.seed = check_int_seed(seed)
        self.contacts = contacts
        self._whole: dict[Hashable, trimesh.Trimesh] = {}
        self._watertight: dict[Hashable, bool] = {}
        self._clouds: dict[tuple, SegmentCloud] = {}
        self._sizes: dict[tuple, float] = {}
        self._targets: dict[tuple, _Target] = {}
        # Meshes holding heavy caches, least recently used first (max_cached_meshes).
        self._recent: OrderedDict[Hashable, None] = OrderedDict()
        self._alignments: dict[tuple, Alignment] = {}
        self._representatives: dict[int, list[tuple]] = {}
        self._counts = {
            "registered": 0,
            "composed": 0,
            "direct_after_composed": 0,
            "direct_unaligned": 0,
        }
        self._seconds = {"registered": 0.0, "composed": 0.0}

    # -- caches ---------------------------------------------------------------
    def _touch(self, mesh: Hashable) -> None:
        """Mark ``mesh``'s heavy caches as just used; with ``max_cached_meshes``, release
        the least recently used meshes' beyond it."""
        if self.max_cached_meshes is None:
            return
        self._recent[mesh] = None
        self._recent.move_to_end(mesh)
        while len(self._recent) > self.max_cached_meshes:
            self.release(next(iter(self._recent)))

    def release(self, mesh: Hashable) -> None:
        """Drop ``mesh``'s heavy caches (its segment clouds, whole-mesh trimesh and
        segment sub-meshes); they are rebuilt, identical, when needed again. The
        caller's ``TransferMesh.surface`` itself is the caller's to keep or drop."""
        self._recent.pop(mesh, None)
        whole = self._whole.pop(mesh, None)
        if whole is not None and whole is not self.meshes[mesh].surface:
            _clear_caches(whole)
        for key in [k for k in self._clouds if k[0] == mesh]:
            del self._clouds[key]
        for key in [k for k in self._targets if k[0] == mesh]:
            _clear_caches(self._targets.pop(key).surface)

    @property
    def cached_meshes(self) -> list[Hashable]:
        """Meshes holding heavy caches now (with ``max_cached_meshes``: least recently
        used first, at most that many)."""
        if self.max_cached_meshes is not None:
            return list(self._recent)
        keys = [k[0] for k in self._clouds] + [k[0] for k in self._targets] + list(self._whole)
        return list(dict.fromkeys(keys))

    def cloud(self, mesh: Hashable, segment: int | None) -> SegmentCloud:
        key = (mesh, segment)
        self._touch(mesh)
        if key not in self._clouds:
            m = self.meshes[mesh]
            rng = np.random.default_rng(_stable_seed(self.seed, "cloud", mesh, segment))
            self._clouds[key] = segment_cloud(
                m.vertices, m.faces, m.segment_faces(segment), rng, self.n_points
            )
        return self._clouds[key]

    def size(self, mesh: Hashable, segment: int | None) -> float:
        """A segment's RMS radius (all faces for None), as its :meth:`cloud`'s ``size``:
        the whitening of its triangles' exact moments, without sampling the cloud (a
        transfer whose alignment was stored needs no cloud)."""
        key = (mesh, segment)
        if key in self._clouds:
            return self._clouds[key].size
        if key not in self._sizes:
            self._sizes[key] = float(whitening_of_surface(self._triangles(mesh, segment)).size)
        return self._sizes[key]

    def _triangles(self, mesh: Hashable, segment: int | None) -> np.ndarray:
        """(f, 3, 3) float64 triangles of a segment (all faces for None)."""
        m = self.meshes[mesh]
        return np.asarray(m.vertices, dtype=np.float64)[
            np.asarray(m.faces)[m.segment_faces(segment)]
        ]

    def _target(self, mesh: Hashable, segment: int | None) -> _Target:
        key = (mesh, segment)
        self._touch(mesh)
        if key not in self._targets:
            m = self.meshes[mesh]
            faces = m.segment_faces(segment)
            sub = m.faces[faces]
            used, inverse = np.unique(sub, return_inverse=True)
            tm = trimesh.Trimesh(m.vertices[used], inverse.reshape(-1, 3), process=False)
            self._targets[key] = _Target(faces, tm)
        return self._targets[key]

    def alignment(self, source: tuple, target: tuple) -> Alignment:
        """Alignment of (mesh, segment) ``source`` onto ``target``, computed once per pair:
        registered, or composed through a representative (``alignment_pairs``)."""
        pair = (source, target)
        if pair not in self._alignments:
            if self.composable(source, target):
                self._compose(pair)
            else:
                self._register(pair)
        return self._alignments[pair]

    def _register(self, pair: tuple) -> Alignment:
        """Register a pair directly (:func:`align_clouds`) and cache it."""
        rng = np.random.default_rng(_stable_seed(self.seed, "align", pair))
        alignment = align_clouds(self.cloud(*pair[0]), self.cloud(*pair[1]), self.params, rng)
        self._cache_registered(pair, alignment)
        return alignment

    def _cache_registered(self, pair: tuple, alignment: Alignment) -> None:
        self._alignments[pair] = alignment
        self._counts["registered"] += 1
        self._seconds["registered"] += float(alignment.seconds)

    # -- representatives -------------------------------------------------------
    def cluster_of(self, key: tuple) -> int | None:
        """Cluster of a (mesh, segment) key; None for a whole mesh or an unclustered segment."""
        mesh, segment = key
        clusters = self.meshes[mesh].clusters
        if segment is None or clusters is None or not 0 <= segment < len(clusters):
            return None
        c = int(clusters[segment])
        return c if c >= 0 else None

    def members_of(self, cluster: int) -> list[tuple]:
        """The (mesh, segment) keys of a cluster, meshes in order."""
        out = []
        for key, m in self.meshes.items():
            if m.clusters is not None:
                out += [(key, int(s)) for s in np.flatnonzero(np.asarray(m.clusters) == cluster)]
        return out

    def set_representatives(self, representatives: dict[int, Sequence[tuple]]) -> None:
        """Fix the representatives of clusters, ``{cluster: [(mesh, segment), ...]}``
        (e.g. those a store chose once for the whole category: medoids of the loaded
        meshes only would differ). Keys not among the meshes are dropped."""
        for cluster, keys in representatives.items():
            self._representatives[int(cluster)] = [(m, int(s)) for m, s in keys if m in self.meshes]

    def representatives_of(self, cluster: int) -> list[tuple]:
        """The cluster's representatives: those set by :meth:`set_representatives`, else
        ``representatives`` medoids of its segments in D2 descriptor on distinct meshes
        (:func:`segxfer.representatives.medoids`, seeded by the transferer's seed and the
        cluster), chosen once."""
        cluster = int(cluster)
        if cluster not in self._representatives:
            members = self.members_of(cluster)
            if not members:
                self._representatives[cluster] = []
                return []
            X = np.stack([self._descriptor(k) for k in members])
            mesh_of = {k: i for i, k in enumerate(self.meshes)}
            idx = medoids(
                X,
                self.n_representatives,
                np.random.default_rng(_stable_seed(self.seed, "representatives", cluster)),
                mesh_index=np.array([mesh_of[k[0]] for k in members], dtype=np.int64),
            )
            self._representatives[cluster] = [members[i] for i in idx.tolist()]
        return list(self._representatives[cluster])

    def _descriptor(self, key: tuple) -> np.ndarray:
        """(d,) float64 D2 descriptor of a segment: the mesh's, else computed (seeded)."""
        mesh, segment = key
        m = self.meshes[mesh]
        if m.descriptors is not None and segment < len(m.descriptors):
            return np.asarray(m.descriptors[segment], dtype=np.float64)
        from segxfer.d2 import d2_histograms, principal_frame, triangle_moments

        tri = self._triangles(mesh, segment)
        if len(tri) == 0:
            return np.full(3 * 128, np.inf)
        flat = tri.reshape(-1, 3)
        area, first, second = triangle_moments(flat, np.arange(len(flat)).reshape(-1, 3))
        frame = principal_frame(float(area.sum()), first.sum(0), second.sum(0))
        rng = np.random.default_rng(_stable_seed(self.seed, "d2", mesh, segment))
        return d2_histograms(tri, frame, rng).ravel()

    def composable(self, source: tuple, target: tuple) -> bool:
        """Whether the pair's map is composed (``alignment_pairs="representatives"``):
        two segments of one cluster on different meshes, neither a representative."""
        if self.alignment_pairs != "representatives" or source[0] == target[0]:
            return False
        cluster = self.cluster_of(source)
        if cluster is None or self.cluster_of(target) != cluster:
            return False
        reps = self.representatives_of(cluster)
        return source not in reps and target not in reps

    def _routes(self, source: tuple, target: tuple) -> list[tuple]:
        """Representatives a composed pair can go through: on neither mesh."""
        reps = self.representatives_of(self.cluster_of(source))
        return [r for r in reps if r[0] not in (source[0], target[0])]

    def registration_pairs(self, segments: Iterable[tuple] | None = None) -> list[tuple]:
        """The pairs registered with ``alignment_pairs="representatives"``: every
        segment (of ``segments``, default all) to and from each representative of its
        cluster on another mesh (:func:`segxfer.representatives.representative_pairs`;
        linear in the number of segments). With ``"all"``: every ordered pair of one
        cluster on different meshes with a segment of ``segments`` (quadratic)."""
        wanted = None if segments is None else set(segments)
        clusters = sorted(
            {
                c
                for key, m in self.meshes.items()
                if m.clusters is not None
                for c in np.asarray(m.clusters).tolist()
                if c >= 0
            }
        )
        out = []
        for cluster in clusters:
            members = self.members_of(cluster)
            if self.alignment_pairs == "representatives":
                reps = self.representatives_of(cluster)
                chosen = members if wanted is None else [k for k in members if k in wanted]
                out += representative_pairs(chosen, reps)
            else:
                out += [
                    (s, t)
                    for s in members
                    for t in members
                    if s[0] != t[0] and (wanted is None or s in wanted or t in wanted)
                ]
        return list(dict.fromkeys(out))

    def support_pairs(self, pairs: Iterable[tuple[tuple, tuple]]) -> list[tuple]:
        """The registrations the composed maps of ``pairs`` go through: ``(s, r)``,
        ``(r, t)`` and the other way, ``(r, s)`` and ``(t, r)`` (each leg is also taken
        from the inverse of the reverse registration, :func:`segxfer.representatives.route_maps`),
        for each composable pair and representative on neither mesh. All are
        :meth:`registration_pairs` (each segment to and from each representative)."""
        out = []
        for s, t in pairs:
            if self.composable(s, t):
                for r in self._routes(s, t):
                    out += [(s, r), (r, t), (r, s), (t, r)]
        return list(dict.fromkeys(out))

    def _route_legs(self, source: tuple, target: tuple, via: tuple, lookup: Callable) -> tuple:
        """``(via, A_{s->r}, A_{r->t}, A_{r->s}, A_{t->r})`` with ``lookup(pair)``."""
        return (
            via,
            lookup((source, via)),
            lookup((via, target)),
            lookup((via, source)),
            lookup((target, via)),
        )

    def _compose(self, pair: tuple) -> Alignment:
        """Compose a pair through its representatives (registering any missing route),
        registering it directly when the composed LCP is below ``compose_min_lcp``."""
        source, target = pair
        routes = [
            self._route_legs(source, target, r, lambda p: self.alignment(*p))
            for r in self._routes(source, target)
        ]
        composed = composed_alignment(
            self.cloud(*source), self.cloud(*target), routes, self.params, self.compose_min_lcp
        )
        if composed is not None:
            self._seconds["composed"] += float(composed.seconds)
        if composed is not None and composed.lcp >= self.compose_min_lcp:
            self._alignments[pair] = composed
            self._counts["composed"] += 1
            return composed
        self._counts["direct_after_composed"] += 1
        direct = self._register(pair)
        self._keep_better(pair, composed, direct)
        return self._alignments[pair]

    def _keep_better(self, pair: tuple, composed: Alignment | None, direct: Alignment) -> None:
        """Cache the composed map instead of the direct one when it scores a lower cost."""
        if composed is not None and composed.ok and (not direct.ok or composed.cost < direct.cost):
            self._alignments[pair] = composed

    @property
    def alignment_counts(self) -> dict[str, float]:
        """What the alignments cost so far: ``registered`` (direct registrations),
        ``composed`` (maps composed and kept), ``direct_after_composed`` (composed maps
        below ``compose_min_lcp``, registered directly), ``direct_unaligned``
        (composable pairs registered directly, ``prefetch(direct_when_unaligned=True)``),
        ``registered_seconds`` and
        ``composed_seconds`` (summed time of each kind, wherever it ran)."""
        return {
            **self._counts,
            "registered_seconds": self._seconds["registered"],
            "composed_seconds": self._seconds["composed"],
        }

    def set_alignment(self, source: tuple, target: tuple, alignment: Alignment) -> None:
        """Put a known alignment of (mesh, segment) ``source`` onto ``target`` in the
        cache (e.g. one stored by an earlier run with the same parameters and seed)."""
        self._alignments[(source, target)] = alignment

    @property
    def alignments(self) -> dict[tuple, Alignment]:
        """The cached alignments, ``{(source, target): Alignment}`` (a copy)."""
        return dict(self._alignments)

    def prefetch(
        self,
        pairs: Iterable[tuple[tuple, tuple]],
        n_jobs: int = 1,
        progress: Callable[[int, int], None] | None = None,
        *,
        direct_when_unaligned: bool = False,
    ) -> int:
        """Compute the missing alignments of ``(source, target)`` pairs and cache them.

        Parameters
        ----------
        pairs : iterable of ((mesh, segment), (mesh, segment))
            The pairs :meth:`transfer` will need; already cached ones are skipped.
        n_jobs : int
            joblib workers (``Parallel(n_jobs)``, within whatever backend is active,
            e.g. a Dask cluster's); 1 = serial :meth:`alignment` calls. A worker gets
            the two segments' triangles, samples their clouds with the seeds
            :meth:`cloud` uses and aligns them with the generator :meth:`alignment`
            uses, so the cache holds exactly what serial calls would compute, for any
            ``n_jobs`` (seeds come from ``repr`` of the keys: use ints or strings).
        progress : callable, optional
            Called with ``(done, total)`` after each alignment.
        direct_when_unaligned : bool
            Not in the paper; with ``alignment_pairs="representatives"``. Register a
            composable pair directly when none of its target's registrations to or
            from the routes' representatives is cached (:meth:`target_aligned`): one
            registration instead of the up to six legs its composition would
            register first. For a caller that reads the registrations a category's
            alignment stored and runs before it has reached every segment (a grasp
            propagated right after an upload); False (default) composes every
            composable pair, registering its missing legs.

        Returns
        -------
        int
            Alignments computed.
        """
        todo = list(dict.fromkeys(p for p in pairs if (p[0], p[1]) not in self._alignments))
        if self.alignment_pairs == "representatives":
            return self._prefetch_composed(todo, n_jobs, progress, direct_when_unaligned)
        return self._register_many(todo, n_jobs, progress)

    def target_aligned(self, source: tuple, target: tuple) -> bool:
        """Whether a registration of ``target`` to or from one of the representatives
        the pair ``(source, target)`` is composed through is cached (for a pair that
        is not :meth:`composable`, True): the category's alignment has reached it."""
        if not self.composable(source, target):
            return True
        return any(
            (r, target) in self._alignments or (target, r) in self._alignments
            for r in self._routes(source, target)
        )

    def _prefetch_composed(
        self,
        todo: list[tuple],
        n_jobs: int,
        progress: Callable[[int, int], None] | None,
        direct_when_unaligned: bool = False,
    ) -> int:
        """:meth:`prefetch` with representatives: the direct pairs and the routes of the
        composable ones registered (fanned out), then the compositions (here), then the
        direct registration of those composing below ``compose_min_lcp`` (fanned out).
        Returns registrations computed."""
        composable = [p for p in todo if self.composable(*p)]
        if direct_when_unaligned:
            unaligned = {p for p in composable if not self.target_aligned(*p)}
            self._counts["direct_unaligned"] += len(unaligned)
            composable = [p for p in composable if p not in unaligned]
        keep = set(composable)
        first = [p for p in todo if p not in keep]
        first += [p for p in self.support_pairs(composable) if p not in self._alignments]
        first = list(dict.fromkeys(first))
        total = len(first) + len(composable)

        def step(done: int, _: int) -> None:
            if progress:
                progress(done, total)

        computed = self._register_many(first, n_jobs, step)
        low: dict[tuple, Alignment | None] = {}
        for k, (source, target) in enumerate(composable, 1):
            routes = [
                self._route_legs(source, target, r, self._alignments.__getitem__)
                for r in self._routes(source, target)
            ]
            composed = composed_alignment(
                self.cloud(*source), self.cloud(*target), routes, self.params, self.compose_min_lcp
            )
            if composed is not None:
                self._seconds["composed"] += float(composed.seconds)
            if composed is not None and composed.lcp >= self.compose_min_lcp:
                self._alignments[(source, target)] = composed
                self._counts["composed"] += 1
            else:
                low[(source, target)] = composed
            step(len(first) + k, total)
        if low:
            self._counts["direct_after_composed"] += len(low)
            computed += self._register_many(list(low), n_jobs)
            for pair, composed in low.items():
                self._keep_better(pair, composed, self._alignments[pair])
        log.debug(
            "prefetched %d pairs: %d registered, %d composed, %d registered after composing low",
            len(todo),
            computed,
            len(composable) - len(low),
            len(low),
        )
        return computed

    def _register_many(
        self, todo: list[tuple], n_jobs: int, progress: Callable[[int, int], None] | None = None
    ) -> int:
        """Register pairs directly (none cached yet), with ``n_jobs`` joblib workers."""
        total = len(todo)
        if n_jobs == 1 or total <= 1:
            for done, pair in enumerate(todo, 1):
                self._register(pair)
                if progress:
                    progress(done, total)
            return total
        # small_gicp's clouds do not pickle: each worker re-samples the two clouds from
        # the segments' triangles with the same seeds (same values as self.cloud's).
        jobs = [
            delayed(_align_segments)(
                self._triangles(*src),
                self._triangles(*tgt),
                self.n_points,
                _stable_seed(self.seed, "cloud", *src),
                _stable_seed(self.seed, "cloud", *tgt),
                self.params,
                _stable_seed(self.seed, "align", (src, tgt)),
            )
            for src, tgt in todo
        ]
        results = Parallel(n_jobs=n_jobs, return_as="generator")(jobs)
        for done, (pair, alignment) in enumerate(zip(todo, results, strict=True), 1):
            self._cache_registered(pair, alignment)
            if progress:
                progress(done, total)
        log.debug("prefetched %d alignments with n_jobs=%d", total, n_jobs)
        return total

    @property
    def n_alignments(self) -> int:
        return len(self._alignments)

    # -- segments and targets ---------------------------------------------------
    def segment_of(self, mesh: Hashable, grasp: Grasp) -> int | None:
        """The source segment of a grasp: that of both contacts, else that of ``c1``."""
        labels = self.meshes[mesh].labels
        if labels is None:
            return None
        return int(labels[grasp.c1.face])

    def targets_for(self, mesh: Hashable, segment: int | None, method: str) -> list[tuple]:
        """(mesh, segment) targets of a grasp: the other segments of its cluster, or other meshes."""
        if method == "full":
            return [(k, None) for k in self.meshes if k != mesh]
        src = self.meshes[mesh]
        if src.clusters is None:
            raise ParameterError(
                f"mesh {mesh!r} has no segment clusters (needed for method='segment')"
            )
        cluster = src.clusters[segment]
        out = []
        for key, m in self.meshes.items():
            if m.clusters is None:
                continue
            for s in np.nonzero(m.clusters == cluster)[0].tolist():
                if (key, s) != (mesh, segment):
                    out.append((key, s))
        return out

    # -- transfer ----------------------------------------------------------------
    def transfer(
        self,
        grasps: Sequence[Grasp] | Grasp,
        source_mesh: Hashable,
        method: str = "segment",
        targets: Iterable[tuple] | None = None,
        source_segment: int | None = None,
        fallback: str | None = None,
    ) -> list[TransferResult]:
        """Transfer grasps of one source mesh to targets.

        Parameters
        ----------
        grasps : Grasp or sequence of Grasp
            On ``source_mesh`` (contacts by face index into its faces).
        source_mesh : hashable
        method : {"segment", "full"}
        targets : iterable of (mesh, segment), optional
            Default: every other segment of each grasp's cluster (``"segment"``),
            or every other mesh (``"full"``; segment None).
        source_segment : int, optional
            Force the source segment (default: :meth:`segment_of` each grasp).
        fallback : {None, "full", "nearest"}
            Not in the paper. With ``method="segment"`` and the default targets,
            every other mesh that got no working transfer of a grasp — no segment
            in its cluster, or every attempt failed — then gets more attempts, so
            no mesh is left without one: ``"nearest"`` first the transfer onto that
            mesh's segment nearest the source segment in D2 descriptor, unless that
            segment was tried already (``fallback="nearest"``, needs
            ``TransferMesh.descriptors``; a failed nearest segment is the right
            part, and another would be another part; a misclustered right part
            is nearer than the segment the cluster put there), then, wherever the
            mesh is still not served, for both: the grasp's whole-mesh transfer
            (``method="full"``, ``fallback="full"``). None (default): the paper's
            method.

        Returns
        -------
        list of TransferResult
            One per (grasp, target), grasps in order, targets in order (the
            fallback transfers of a grasp after its segment transfers).
        """
        if method not in METHODS:
            raise ParameterError(f"method must be one of {METHODS}, got {method!r}")
        if fallback not in FALLBACKS:
            raise ParameterError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        if isinstance(grasps, Grasp):
            grasps = [grasps]
        src = self.meshes[source_mesh]
        # Group grasps by source segment, so every pair is aligned once and its rays batched.
        groups: dict[int | None, list[int]] = {}
        early: dict[int, TransferResult] = {}
        for i, g in enumerate(grasps):
            if method == "full":
                seg = None
            elif src.labels is None:
                early[i] = self._failure(g, "no_segment", method, source_mesh, None, None, None)
                continue
            else:
                seg = self.segment_of(source_mesh, g) if source_segment is None else source_segment
                if src.labels[g.c1.face] != seg and src.labels[g.c2.face] != seg:
                    early[i] = self._failure(g, "off_segment", method, source_mesh, seg, None, None)
                    continue
            groups.setdefault(seg, []).append(i)
        per_grasp: dict[int, list[TransferResult]] = {i: [r] for i, r in early.items()}
        target_list = None if targets is None else list(targets)
        for seg, idx in groups.items():
            tlist = (
                target_list
                if target_list is not None
                else self.targets_for(source_mesh, seg, method)
            )
            for tgt in tlist:
                for i, res in zip(
                    idx,
                    self._transfer_pair([grasps[i] for i in idx], source_mesh, seg, tgt, method),
                    strict=True,
                ):
                    per_grasp.setdefault(i, []).append(res)
        if fallback is not None and method == "segment" and target_list is None:
            if fallback == "nearest":
                self._fall_back_to_nearest(grasps, source_mesh, per_grasp, source_segment)
            self._fall_back_to_full(grasps, source_mesh, per_grasp)
        return [r for i in range(len(grasps)) for r in per_grasp.get(i, [])]

    def _unserved(
        self,
        n: int,
        source_mesh: Hashable,
        per_grasp: dict[int, list[TransferResult]],
        by_segment: bool = False,
    ) -> dict:
        """``{mesh: [grasp index, ...]}``: the other meshes each grasp has no working
        transfer on (with ``by_segment``, only grasps that have a source segment)."""
        needs: dict[Hashable, list[int]] = {}
        for i in range(n):
            results = per_grasp.get(i, [])
            if by_segment and any(r.reason in ("off_segment", "no_segment") for r in results):
                continue
            served = {r.target_mesh for r in results if r.ok}
            for key in self.meshes:
                if key != source_mesh and key not in served:
                    needs.setdefault(key, []).append(i)
        return needs

    def nearest_segment(
        self, mesh: Hashable, segment: int, target_mesh: Hashable, exclude: Iterable[int] = ()
    ) -> int | None:
        """The segment of ``target_mesh`` nearest segment ``segment`` of ``mesh`` in D2
        descriptor (Euclidean), leaving out ``exclude``; None without descriptors."""
        src, tgt = self.meshes[mesh], self.meshes[target_mesh]
        if src.descriptors is None or tgt.descriptors is None or tgt.labels is None:
            return None
        d = np.linalg.norm(
            np.asarray(tgt.descriptors) - np.asarray(src.descriptors)[segment], axis=1
        )
        d[[s for s in exclude if 0 <= s < len(d)]] = np.inf
        d[~np.isin(np.arange(len(d)), tgt.labels)] = np.inf  # no faces: no segment
        best = int(np.argmin(d))
        return best if np.isfinite(d[best]) else None

    def _fall_back_to_nearest(
        self,
        grasps: Sequence[Grasp],
        source_mesh: Hashable,
        per_grasp: dict[int, list[TransferResult]],
        source_segment: int | None,
    ) -> None:
        """Transfers onto the nearest segment of each mesh a grasp did not reach, unless tried."""
        needs = self._unserved(len(grasps), source_mesh, per_grasp, by_segment=True)
        jobs: dict[tuple, list[int]] = {}
        nearest: dict[tuple, int | None] = {}
        for key, idx in needs.items():
            for i in idx:
                seg = (
                    self.segment_of(source_mesh, grasps[i])
                    if source_segment is None
                    else source_segment
                )
                if (seg, key) not in nearest:
                    nearest[(seg, key)] = self.nearest_segment(source_mesh, seg, key)
                near = nearest[(seg, key)]
                tried = {r.target_segment for r in per_grasp.get(i, []) if r.target_mesh == key}
                # Only a segment nearer than every one tried: when the cluster's segment
                # there failed and is the nearest, any other is another part.
                if near is not None and near not in tried:
                    jobs.setdefault((seg, key, near), []).append(i)
        for (seg, key, near), idx in jobs.items():
            results = self._transfer_pair(
                [grasps[i] for i in idx], source_mesh, seg, (key, near), "segment"
            )
            for i, res in zip(idx, results, strict=True):
                per_grasp.setdefault(i, []).append(replace(res, fallback="nearest"))

    def _fall_back_to_full(
        self,
        grasps: Sequence[Grasp],
        source_mesh: Hashable,
        per_grasp: dict[int, list[TransferResult]],
    ) -> None:
        """Whole-mesh transfers of every grasp onto each other mesh it did not reach."""
        for key, idx in self._unserved(len(grasps), source_mesh, per_grasp).items():
            results = self._transfer_pair(
                [grasps[i] for i in idx], source_mesh, None, (key, None), "full"
            )
            for i, res in zip(idx, results, strict=True):
                per_grasp.setdefault(i, []).append(replace(res, fallback="full"))

    def _failure(
        self, g, reason, method, source_mesh, source_segment, target, alignment, seconds=0.0
    ):
        return TransferResult(
            source_grasp=g,
            grasp=None,
            reason=reason,
            method=method,
            source_mesh=source_mesh,
            target_mesh=None if target is None else target[0],
            source_segment=source_segment,
            target_segment=None if target is None else target[1],
            transform=alignment.matrix if alignment is not None else np.full((4, 4), np.nan),
            lcp=alignment.lcp if alignment is not None else float("nan"),
            rms=alignment.rms if alignment is not None else float("nan"),
            path=alignment.path if alignment is not None else "none",
            seconds=seconds,
        )

    def _transfer_pair(
        self,
        grasps: list[Grasp],
        source_mesh: Hashable,
        source_segment: int | None,
        target: tuple,
        method: str,
    ) -> list[TransferResult]:
        start = time.perf_counter()
        alignment = self.alignment((source_mesh, source_segment), target)
        src = self.meshes[source_mesh]
        n = len(grasps)
        if not alignment.ok:
            secs = (time.perf_counter() - start) / n
            return [
                self._failure(
                    g, "no_alignment", method, source_mesh, source_segment, target, alignment, secs
                )
                for g in grasps
            ]
        faces = np.array([[g.c1.face, g.c2.face] for g in grasps], dtype=np.int64)
        bary = np.array([[g.c1.barycentric, g.c2.barycentric] for g in grasps], dtype=np.float64)
        points = contacts_from_barycentric(
            src.vertices, src.faces, faces.ravel(), bary.reshape(-1, 3)
        )
        mapped = alignment.map_points(points).reshape(n, 2, 3)
        if self.contacts == "jaws":
            widths = np.linalg.norm(
                points.reshape(n, 2, 3)[:, 1] - points.reshape(n, 2, 3)[:, 0], axis=1
            )
            both = np.zeros(n, dtype=bool)
            if (
                self.on_segment == "as_source"
                and src.labels is not None
                and source_segment is not None
            ):
                both = (np.asarray(src.labels)[faces] == source_segment).all(axis=1)
            picks = self._jaw_contacts(mapped, target, widths, both)
        else:
            picks = self._segment_contacts(mapped, target)
        tmesh = self.meshes[target[0]]
        normals = self.surface(target[0]).face_normals
        out = []
        for k, (g, (reason, pick, repaired)) in enumerate(zip(grasps, picks, strict=True)):
            secs = (time.perf_counter() - start) / n
            new = None
            if reason is None:
                (f1, q1), (f2, q2) = pick
                width = float(np.linalg.norm(q2 - q1))
                if width > self.gripper.max_opening:
                    reason = "too_wide"
                elif width <= self.gripper.min_opening:
                    reason = "too_narrow"
                else:
                    try:
                        # on_face snaps float32 ray hits back onto their triangles.
                        new = Grasp(
                            Contact.on_face(tmesh.vertices, tmesh.faces, int(f1), q1),
                            Contact.on_face(tmesh.vertices, tmesh.faces, int(f2), q2),
                        )
                    except GraspError:
                        reason = "too_narrow"
            if new is None:
                out.append(
                    self._failure(
                        g, reason, method, source_mesh, source_segment, target, alignment, secs
                    )
                )
                continue
            out.append(
                TransferResult(
                    source_grasp=g,
                    grasp=new,
                    reason=None,
                    method=method,
                    source_mesh=source_mesh,
                    target_mesh=target[0],
                    source_segment=source_segment,
                    target_segment=target[1],
                    transform=alignment.matrix,
                    lcp=alignment.lcp,
                    rms=alignment.rms,
                    path=alignment.path,
                    seconds=secs,
                    repaired=repaired,
                    **_fit(points.reshape(n, 2, 3)[k], mapped[k], new, normals),
                )
            )
        return out

    def surface(self, mesh: Hashable) -> trimesh.Trimesh:
        """The whole mesh as a trimesh (the caller's ``surface`` when given; cached, and
        released with the mesh's other heavy caches, see ``max_cached_meshes``): the
        one the transfers cast their rays on, so robustness or re-planning on it
        shares its ray accelerator."""
        self._touch(mesh)
        if mesh not in self._whole:
            m = self.meshes[mesh]
            self._whole[mesh] = (
                m.surface
                if m.surface is not None
                else trimesh.Trimesh(m.vertices, m.faces, process=False)
            )
        return self._whole[mesh]

    def watertight(self, mesh: Hashable) -> bool:
        """Whether the whole mesh is watertight (:func:`segxfer.mesh.is_watertight` of
        its faces, cached): what closing the jaws on it asks."""
        if mesh not in self._watertight:
            self._watertight[mesh] = is_watertight(self.meshes[mesh].faces)
        return self._watertight[mesh]

    def _segment_contacts(self, mapped: np.ndarray, target: tuple) -> list[tuple]:
        """Per line ``mapped (n, 2, 3)``: (reason, ((face, point), (face, point))) on the target segment."""
        tgt = self._target(*target)
        tmesh = self.meshes[target[0]]
        out = []
        for k, (s, pts, tris, entering) in enumerate(
            _line_crossings(tgt.surface, mapped[:, 0], mapped[:, 1])
        ):
            pick = _choose_contacts(s, pts, tris, entering, mapped[k, 0], mapped[k, 1])
            if pick is None:
                out.append(("no_intersection", None, False))
                continue
            (p1, t1), (p2, t2) = pick
            local = np.array([t1, t2])
            b = barycentric_of(tgt.surface.vertices, tgt.surface.faces, local, np.array([p1, p2]))
            glob = tgt.faces[local]
            q = contacts_from_barycentric(tmesh.vertices, tmesh.faces, glob, b)
            out.append((None, ((glob[0], q[0]), (glob[1], q[1])), False))
        return out

    def _jaw_contacts(
        self,
        mapped: np.ndarray,
        target: tuple,
        widths: np.ndarray | None = None,
        both: np.ndarray | None = None,
    ) -> list[tuple]:
        """Per line: the jaws closed along it on the whole target mesh (see ``contacts="jaws"``);
        ``widths (n,) float64`` are the source grasps' widths (for ``max_offset``);
        ``both (n,) bool`` marks the lines whose two contacts must touch the target
        segment (``on_segment="as_source"``), the others need one."""
        both = np.zeros(len(mapped), dtype=bool) if both is None else np.asarray(both, bool)
        mesh_key, segment = target
        whole = self.surface(mesh_key)
        d = mapped[:, 1] - mapped[:, 0]
        # Centre the jaws on the material the line crosses nearest the mapped contacts
        # (the entering and leaving crossings of the whole mesh, as for "segment"),
        # falling back to the mapped midpoint when it crosses none.
        centers = mapped.mean(axis=1)
        for k, (s, pts, tris, entering) in enumerate(
            _line_crossings(whole, mapped[:, 0], mapped[:, 1])
        ):
            pick = _choose_contacts(s, pts, tris, entering, mapped[k, 0], mapped[k, 1])
            if pick is not None:
                centers[k] = 0.5 * (pick[0][0] + pick[1][0])
        jaws = close_jaws(
            whole,
            centers,
            d,
            self.gripper.max_opening,
            self.gripper.min_opening,
            watertight=self.watertight(mesh_key),
        )
        labels = self.meshes[mesh_key].labels
        on = None
        if segment is not None and labels is not None:
            on = labels == segment
        closed = self._in_closure(jaws)
        near = self._near_mapped(jaws.points, mapped, widths)
        out = []
        for k in range(len(mapped)):
            code = JAW_FAILURES[int(jaws.failure[k])]
            f = jaws.faces[k]
            if code != "ok":
                out.append(
                    (
                        {"miss": "no_intersection", "one_jaw_misses": "no_intersection"}.get(
                            code, code
                        ),
                        None,
                        False,
                    )
                )
            elif on is not None and not (on[f].all() if both[k] else on[f].any()):
                out.append(("missed_segment", None, False))
            elif not closed[k]:
                out.append(("no_force_closure", None, False))
            elif not near[k]:
                out.append(("off_target", None, False))
            else:
                out.append((None, ((f[0], jaws.points[k, 0]), (f[1], jaws.points[k, 1])), False))
        failed = [k for k, o in enumerate(out) if o[0] is not None]
        if self.repair and failed:
            self._repair(out, failed, whole, centers, d, on, target, mapped, widths, both)
        return out

    def _in_closure(self, jaws) -> np.ndarray:
        """(n,) bool: closed jaws in force closure (all True without ``closure``)."""
        if self.closure is None:
            return np.ones(len(jaws.failure), dtype=bool)
        fc = np.zeros(len(jaws.failure), dtype=bool)
        ok = jaws.ok
        if ok.any():
            fc[ok] = force_closure(jaws.points[ok], jaws.normals[ok], self.closure)
        return fc

    def _near_mapped(
        self, points: np.ndarray, mapped: np.ndarray, widths: np.ndarray | None
    ) -> np.ndarray:
        """(n,) bool: contacts ``points (n, 2, 3)`` within ``max_offset`` source widths of
        ``mapped (n, 2, 3)`` (all True without ``max_offset`` or ``widths``)."""
        if self.max_offset is None or widths is None:
            return np.ones(len(points), dtype=bool)
        with np.errstate(invalid="ignore"):
            off = np.linalg.norm(points - mapped, axis=2).max(axis=1)
            return off <= self.max_offset * np.asarray(widths, dtype=np.float64)

    def _repair(
        self, out, failed, whole, centers, d, on, target, mapped, widths, need_both
    ) -> None:
        """Replace failed entries of ``out`` by the nearest working line, when one is found
        (for the lines of ``need_both (n,) bool``, one with both contacts on the segment)."""
        m = self.repair
        rng = np.random.default_rng(
            _stable_seed(self.seed, "repair", target, mapped[failed].round(12).tobytes())
        )
        radius = self.repair_radius * self.size(*target)
        unit = d[failed] / np.maximum(np.linalg.norm(d[failed], axis=1, keepdims=True), 1e-300)
        cand_c, cand_a, cost = [], [], []
        for i, k in enumerate(failed):
            c, a = lines_near(centers[k], unit[i], radius, self.repair_angle, m, rng)
            cand_c.append(c)
            cand_a.append(a)
            # Nearest first: centre displacement and axis angle, each relative to its bound.
            shift = np.linalg.norm(c - centers[k], axis=1) / max(radius, 1e-300)
            angle = np.arccos(np.clip(a @ unit[i], -1.0, 1.0)) / max(self.repair_angle, 1e-300)
            cost.append(shift + angle)
        jaws = close_jaws(
            whole,
            np.concatenate(cand_c),
            np.concatenate(cand_a),
            self.gripper.max_opening,
            self.gripper.min_opening,
            watertight=self.watertight(target[0]),
        )
        near = self._near_mapped(
            jaws.points,
            np.repeat(mapped[failed], m, axis=0),
            None if widths is None else np.repeat(np.asarray(widths)[failed], m),
        )
        good = (jaws.ok & self._in_closure(jaws) & near).reshape(len(failed), m)
        faces = jaws.faces.reshape(len(failed), m, 2)
        points = jaws.points.reshape(len(failed), m, 2, 3)
        both = np.ones_like(good)
        if on is not None:
            touched = on[np.maximum(faces, 0)]
            both = touched.all(axis=2)
            good &= np.where(need_both[failed][:, None], both, touched.any(axis=2))
        for i, k in enumerate(failed):
            if not good[i].any():
                continue
            # Lines holding the target segment with both jaws first, then the nearest.
            pool = good[i] & both[i] if (good[i] & both[i]).any() else good[i]
            j = int(np.flatnonzero(pool)[np.argmin(cost[i][pool])])
            f, p = faces[i, j], points[i, j]
            out[k] = (None, ((f[0], p[0]), (f[1], p[1])), True)


def _fit(source: np.ndarray, mapped: np.ndarray, grasp: Grasp, normals: np.ndarray) -> dict:
    """How well a transferred grasp fits its map: :class:`TransferResult`'s ``offset``,
    ``width_ratio`` and ``cone_angle`` from the source contacts ``(2, 3)``, the mapped
    contacts ``(2, 3)``, the target grasp and the target's face normals ``(m, 3)``."""
    width = max(float(np.linalg.norm(source[1] - source[0])), 1e-300)
    q = np.stack([grasp.c1.point, grasp.c2.point])
    offset = float(np.linalg.norm(q - mapped, axis=1).max()) / width
    axis = q[1] - q[0]
    axis = axis / max(float(np.linalg.norm(axis)), 1e-300)
    # Inward normals should point along +axis at c1 and -axis at c2.
    cos = np.array([-normals[grasp.c1.face] @ axis, normals[grasp.c2.face] @ axis])
    cone = float(np.arccos(np.clip(cos.min(), -1.0, 1.0)))
    return {
        "offset": offset,
        "width_ratio": float(np.linalg.norm(q[1] - q[0])) / width,
        "cone_angle": cone,
    }


def _align_segments(
    source: np.ndarray,
    target: np.ndarray,
    n_points: int,
    source_seed: int,
    target_seed: int,
    params: AlignmentParams,
    align_seed: int,
) -> Alignment:
    """:func:`align_clouds` of two segments given as ``(f, 3, 3) float64`` triangles.

    The clouds are sampled as :meth:`GraspTransferer.cloud` samples them (same seeds,
    same triangles in the same order), so the result equals the serial one; runs in a
    joblib worker (:meth:`GraspTransferer.prefetch`).
    """
    clouds = []
    for tri, seed in ((source, source_seed), (target, target_seed)):
        vertices = tri.reshape(-1, 3)
        faces = np.arange(len(vertices), dtype=np.int64).reshape(-1, 3)
        clouds.append(segment_cloud(vertices, faces, None, np.random.default_rng(seed), n_points))
    return align_clouds(clouds[0], clouds[1], params, np.random.default_rng(align_seed))


def _line_crossings(mesh: trimesh.Trimesh, a: np.ndarray, b: np.ndarray):
    """Every crossing of the lines through ``a[i]``, ``b[i]`` with the mesh.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    a, b : (n, 3) float64

    Returns
    -------
    list of (s, points, triangles, entering) per line
        ``s`` (h,) float64 position along the line (0 at a, 1 at b), sorted;
        ``points`` (h, 3); ``triangles`` (h,) int64; ``entering`` (h,) bool, True
        where the line (oriented from a to b) enters the surface.
    """
    d = b - a
    length = np.linalg.norm(d, axis=1)
    good = length > 0
    direction = np.where(good[:, None], d / np.where(good, length, 1.0)[:, None], [1.0, 0.0, 0.0])
    extent = float(np.linalg.norm(mesh.extents)) + 1.0
    origins = a - direction * (extent + np.linalg.norm(a - mesh.centroid, axis=1))[:, None]
    locs, ray_idx, tri_idx = mesh.ray.intersects_location(origins, direction, multiple_hits=True)
    # Without hits some trimesh/embreex versions return locations of shape (0,).
    locs = np.asarray(locs, dtype=np.float64).reshape(-1, 3)
    ray_idx = np.asarray(ray_idx, dtype=np.int64)
    tri_idx = np.asarray(tri_idx, dtype=np.int64)
    normals = mesh.face_normals[tri_idx] if len(tri_idx) else np.zeros((0, 3))
    s_all = (
        np.einsum("ij,ij->i", locs - a[ray_idx], direction[ray_idx])
        / np.where(good, length, 1.0)[ray_idx]
    )
    entering_all = np.einsum("ij,ij->i", normals, direction[ray_idx]) < 0
    out = []
    order = np.lexsort((s_all, ray_idx))
    ray_sorted = ray_idx[order]
    bounds = np.searchsorted(ray_sorted, np.arange(len(a) + 1))
    for i in range(len(a)):
        sel = order[bounds[i] : bounds[i + 1]]
        if not good[i]:
            sel = sel[:0]
        out.append((s_all[sel], locs[sel], tri_idx[sel].astype(np.int64), entering_all[sel]))
    return out


def _choose_contacts(s, points, tris, entering, a, b):
    """Entering crossing nearest to a, then leaving crossing nearest to b after it."""
    if len(s) < 2:
        return None
    enter = np.nonzero(entering)[0]
    leave = np.nonzero(~entering)[0]
    if len(enter) == 0 or len(leave) == 0:
        return None
    i = enter[np.argmin(np.abs(s[enter]))]
    after = leave[s[leave] > s[i]]
    if len(after) == 0:
        return None
    j = after[np.argmin(np.abs(s[after] - 1.0))]
    return (points[i], int(tris[i])), (points[j], int(tris[j]))
