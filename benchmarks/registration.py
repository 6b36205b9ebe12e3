"""Registration of segment pairs on the Princeton Segmentation Benchmark: accuracy and speed.

Measures, on real segments of the four PSB categories of the paper:

1. **Recovery of a known rigid motion.** A segment is sampled as the source cloud
   (:func:`segxfer.alignment.segment_cloud`, 2,000 points); the same segment,
   moved by a random rotation and translation, is sampled independently as the
   target cloud, with Gaussian noise of sigma = 1 % of the segment's bounding-box
   diagonal added to the target's samples before whitening (``--noise-mode
   samples``, the default: the whitening stays the exact moved surface's) or to
   the moved mesh vertices before sampling (``--noise-mode vertices``).
   :func:`segxfer.alignment.align_clouds` is run with the default parameters and
   its composite map (``Alignment.map_points``, source coordinates -> target
   coordinates) is applied to the segment's noise-free vertices and compared
   with the true moved vertices. Success: the rotation of the composite linear
   part (polar decomposition) is within 2 degrees of the true one and the largest
   vertex error is within 1 % of the segment's size. A failure that maps every
   vertex within 1 % of size of the true moved *surface* and scores an LCP as
   high as the true pose's (within 0.02, the true pose refined by the same ICP)
   is a *symmetric* outcome (a rotationally symmetric segment has several
   equally good poses), counted apart from the failures. The *oracle* column
   judges the same refinement started from the true pose (``refine_map`` then
   ``polish_map``): the ceiling the refinement allows on that noise.
2. **Speed of one alignment**, ``align_clouds`` alone with the clouds built
   beforehand, pinned to one core with one BLAS/OpenMP thread: on the pairs
   of (1), and on real cross-mesh pairs (each segment of a few source meshes
   against every segment of the other meshes of its category in the same
   cluster, :func:`segxfer.clustering.cluster_segments`; without that module,
   against the segment of each other mesh nearest in D2 distance). Super4PCS
   runs on most cross-mesh pairs and takes seconds there, so only a random
   subset is timed (``--cross-pairs``, ``--cross-seconds`` per category).
   Whether Super4PCS ran inside ``align_clouds`` (and for how long) is recorded
   by wrapping ``segxfer.super4pcs.super4pcs`` (behaviour unchanged).
3. **Super4PCS alone** (:func:`segxfer.super4pcs.super4pcs` on the whitened
   clouds, its result turned into the composite map as ``align_clouds`` does):
   time and success on the pairs of (1).
4. Open3D RANSAC + FPFH on the same pairs, when ``open3d`` is importable.

    python benchmarks/registration.py
    python benchmarks/registration.py --categories cup,bearing --meshes-per-category 2 --trials 3
    python benchmarks/registration.py --align-params '{"super4pcs": false}' --no-super4pcs

Segments are segxfer's own (``segment_category`` on each category's 20 meshes,
``--jobs`` processes, before the timing starts; per-face labels cached under
``--cache-dir``) or, with ``--segments human``, the first human segmentation of
each model for parts 1 and 3 (part 2's cross-mesh pairs always use segxfer's,
the clustering needs their descriptors). Prints a Markdown table; ``--json``
writes every figure, one row per pair.

The data is read from ``--psb``, ``$SEGXFER_PSB_DIR`` or ``../shared/data/psb``;
without it the script says so and exits 0.
"""

from __future__ import annotations

import os

# One thread everywhere: set before numpy (and its BLAS) is first imported.
for _var in (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

CATEGORIES = ("cup", "glasses", "plier", "bearing")
#: Success thresholds.
MAX_ROTATION_DEG = 2.0
MAX_ERROR_FRACTION = 0.01
#: A failed alignment that maps the segment onto its own surface (within
#: MAX_ERROR_FRACTION) with an LCP at least the true pose's minus this is "symmetric".
SYMMETRY_LCP_TOL = 0.02
#: Failures within this rotation error are "near misses" (accuracy, not a wrong pose).
NEAR_MISS_DEG = 10.0
#: Source files whose content decides the cached segmentation.
_SEGMENTATION_SOURCES = (
    "segmentation.py",
    "candidates.py",
    "selection.py",
    "d2.py",
    "hierarchical.py",
    "fuzzy_cuts.py",
    "dual_graph.py",
    "mesh.py",
    "io.py",
)


# ------------------------------------------------------------------------ segments


@dataclass
class CategoryData:
    """The meshes of one category and segxfer's segmentation of them."""

    name: str
    model_ids: list[int]
    meshes: list  # segxfer.mesh.Mesh
    labels: list[np.ndarray]  # per kept face, segxfer's segmentation
    descriptors: list[np.ndarray]  # (s, 384) per mesh
    d2: list[np.ndarray]  # (s, 3, b) per mesh
    eigenvalues: list[np.ndarray]  # (s, 3) per mesh
    human: list[np.ndarray | None] = field(default_factory=list)  # per kept face
    segmentation_seconds: float | None = None  # None when read from the cache


def _cache_key(category: str, models, seed: int, params: dict) -> str:
    import segxfer

    h = hashlib.sha1()
    h.update(json.dumps([category, seed, params], sort_keys=True, default=str).encode())
    for m in models:
        st = m.mesh_path.stat()
        h.update(f"{m.model_id}:{st.st_size}:{st.st_mtime_ns}".encode())
    pkg = Path(segxfer.__file__).parent
    for name in _SEGMENTATION_SOURCES:
        path = pkg / name
        if path.is_file():
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def load_category(
    root: Path, category: str, seed: int, jobs: int, cache_dir: Path | None, want_human: bool
) -> CategoryData:
    """Load a category's meshes and segment them with segxfer (or read the cached labels)."""
    from segxfer.datasets.psb import list_models, load_human_segmentations
    from segxfer.io import load_mesh
    from segxfer.segmentation import SegmentationParams, segment_category

    models = list_models(root, category)
    meshes = [load_mesh(m.mesh_path) for m in models]
    params = SegmentationParams()
    cache = None
    if cache_dir is not None:
        cache = cache_dir / f"{category}-{_cache_key(category, models, seed, params.as_dict())}.npz"
    seconds = None
    if cache is not None and cache.is_file():
        z = np.load(cache)
        n = len(models)
        labels = [z[f"labels_{i}"] for i in range(n)]
        descriptors = [z[f"desc_{i}"] for i in range(n)]
        d2 = [z[f"d2_{i}"] for i in range(n)]
        eig = [z[f"eig_{i}"] for i in range(n)]
    else:
        from joblib.externals.loky import get_reusable_executor

        start = time.perf_counter()
        result = segment_category(meshes, params, seed=seed, n_jobs=jobs)
        seconds = time.perf_counter() - start
        get_reusable_executor().shutdown(wait=True)
        labels = [np.asarray(s.labels, dtype=np.int64) for s in result.meshes]
        descriptors = [np.stack([g.descriptor for g in s.segments]) for s in result.meshes]
        d2 = [np.stack([g.d2 for g in s.segments]) for s in result.meshes]
        eig = [np.stack([g.eigenvalues for g in s.segments]) for s in result.meshes]
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            arrays = {}
            for i in range(len(models)):
                arrays[f"labels_{i}"] = labels[i]
                arrays[f"desc_{i}"] = descriptors[i]
                arrays[f"d2_{i}"] = d2[i]
                arrays[f"eig_{i}"] = eig[i]
            tmp = cache.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, **arrays)
            tmp.replace(cache)
    human = []
    if want_human:
        for model, mesh in zip(models, meshes, strict=True):
            refs = load_human_segmentations(model, mesh.n_input_faces)
            human.append(np.asarray(refs[0])[mesh.input_face_index] if refs else None)
    return CategoryData(
        category, [m.model_id for m in models], meshes, labels, descriptors, d2, eig, human, seconds
    )


def source_mesh_indices(n_meshes: int, k: int) -> list[int]:
    """``k`` mesh indices spread evenly over ``0..n-1``."""
    k = max(1, min(k, n_meshes))
    return sorted({int(x) for x in np.rint(np.linspace(0, n_meshes - 1, k))})


# ------------------------------------------------------------------ geometry helpers


def _rigid4(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = t
    return m


def _polar_rotation(A: np.ndarray) -> np.ndarray:
    """The rotation factor of the polar decomposition of ``A`` (3, 3)."""
    u, _, vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


@dataclass
class RigidPair:
    """A segment and a randomly moved, noisy, resampled copy of it."""

    category: str
    model_id: int
    segment: int
    trial: int
    n_faces: int
    size: float
    src: object  # SegmentCloud
    tgt: object
    vertices: np.ndarray  # (k, 3) the segment's vertices, noise-free
    moved: np.ndarray  # (k, 3) their true images
    faces: np.ndarray  # (f, 3) the segment's faces, indices into ``vertices``
    centroid: np.ndarray
    R0: np.ndarray
    t0: np.ndarray
    true_lcp: float  # LCP of the true pose, best of unrefined and ICP-refined
    ambiguity: float  # max over both clouds of Whitening.ambiguity
    oracle: np.ndarray  # (4, 4) the refinement of align_clouds started from the true pose
    _surface: object = field(default=None, repr=False)

    def surface_distance(self, points: np.ndarray, rng: np.random.Generator) -> float:
        """Largest distance (fraction of size) from ``points`` (at most 2,000 of them) to
        the true moved, noise-free segment surface."""
        import trimesh

        if self._surface is None:
            self._surface = trimesh.Trimesh(self.moved, self.faces, process=False)
        if len(points) > 2000:
            points = points[rng.choice(len(points), 2000, replace=False)]
        _, dist, _ = trimesh.proximity.closest_point(self._surface, points)
        return float(np.max(dist)) / self.size


class _NoisySamples:
    """Adds Gaussian noise to what ``segxfer.alignment.sample_surface`` returns, while active.

    ``segment_cloud`` computes the whitening from the exact triangles and then
    whitens ``sample_surface``'s points; with this patch in place the noise is
    added to the samples in original coordinates, before whitening.
    """

    def __init__(self, sigma: float, rng: np.random.Generator):
        self.sigma, self.rng, self.calls = sigma, rng, 0

    def __enter__(self):
        import segxfer.alignment as mod

        self.mod, self.original = mod, mod.sample_surface

        def noisy(tri, n, rng):
            self.calls += 1
            pts = self.original(tri, n, rng)
            return pts + self.rng.normal(scale=self.sigma, size=pts.shape)

        mod.sample_surface = noisy
        return self

    def __exit__(self, *exc):
        self.mod.sample_surface = self.original
        return False


def make_rigid_pair(mesh, face_ids, rng, n_points, noise, noise_mode, params, meta) -> RigidPair:
    from segxfer.alignment import polish_map, refine_map, score_map, segment_cloud
    from segxfer.rigid import random_rotation

    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces)
    vid = np.unique(F[face_ids])
    size = float(np.linalg.norm(np.ptp(V[vid], axis=0)))
    src = segment_cloud(V, F, face_ids, rng, n_points)
    R0 = random_rotation(rng)
    t0 = rng.uniform(-1.0, 1.0, 3) * size
    moved = V @ R0.T + t0
    if noise_mode == "vertices":
        noisy = moved.copy()
        noisy[vid] += rng.normal(scale=noise * size, size=(len(vid), 3))
        tgt = segment_cloud(noisy, F, face_ids, rng, n_points)
    else:
        with _NoisySamples(noise * size, rng) as patch:
            tgt = segment_cloud(moved, F, face_ids, rng, n_points)
        if patch.calls != 1:
            raise RuntimeError(
                "segment_cloud no longer samples through "
                "segxfer.alignment.sample_surface; --noise-mode samples needs updating"
            )
    # The true map from source to target coordinates, and the LCP it scores (as is and
    # after the same ICP refinement align_clouds applies).
    T_true = _rigid4(R0, t0)
    refined = refine_map(src, tgt, T_true, params)
    true_lcp = max(
        score_map(src, tgt, T_true, params.delta)[0], score_map(src, tgt, refined, params.delta)[0]
    )
    # The oracle: align_clouds' refinement (ICP, then the polish) started from the true pose.
    oracle = polish_map(src, tgt, refined, params) if params.refine else T_true
    return RigidPair(
        meta[0],
        meta[1],
        meta[2],
        meta[3],
        len(face_ids),
        size,
        src,
        tgt,
        V[vid],
        moved[vid],
        np.searchsorted(vid, F[face_ids]),
        src.whitening.centroid,
        R0,
        t0,
        true_lcp,
        max(src.whitening.ambiguity, tgt.whitening.ambiguity),
        oracle,
    )


def judge(pair: RigidPair, composite: np.ndarray, lcp: float) -> dict:
    """Errors of a composite source -> target map (4, 4) and the outcome.

    ``ok``: within 2 degrees and 1 % of size. ``symmetric``: not ok, but the map
    puts every vertex of the segment within 1 % of size of the true moved surface
    *and* scores an LCP at least the true pose's minus 0.02 — another pose as good
    as the true one, i.e. a (near) symmetry of the segment. ``fail``: the rest;
    ``near_miss`` marks the failures within 10 degrees (accuracy, not a wrong pose),
    ``equal_lcp_fail`` those whose LCP is as high as the true pose's (the score
    cannot tell them from it).
    """
    from segxfer.rigid import rotation_angle

    A, b = composite[:3, :3], composite[:3, 3]
    mapped = pair.vertices @ A.T + b
    err = np.linalg.norm(mapped - pair.moved, axis=1) / pair.size
    rot = float(np.degrees(rotation_angle(_polar_rotation(A), pair.R0)))
    c = pair.centroid
    trans = float(np.linalg.norm(A @ c + b - (pair.R0 @ c + pair.t0)) / pair.size)
    ok = rot <= MAX_ROTATION_DEG and float(err.max()) <= MAX_ERROR_FRACTION
    surface = None
    same_lcp = lcp >= pair.true_lcp - SYMMETRY_LCP_TOL
    if ok:
        outcome = "ok"
    else:
        surface = pair.surface_distance(mapped, np.random.default_rng(0))
        outcome = "symmetric" if surface <= MAX_ERROR_FRACTION and same_lcp else "fail"
    return {
        "rotation_deg": rot,
        "max_error": float(err.max()),
        "mean_error": float(err.mean()),
        "translation_error": trans,
        "surface_distance": surface,
        "lcp": float(lcp),
        "true_lcp": pair.true_lcp,
        "outcome": outcome,
        "near_miss": outcome == "fail" and rot < NEAR_MISS_DEG,
        "equal_lcp_fail": outcome == "fail" and same_lcp,
    }


def _pair_meta(pair: RigidPair) -> dict:
    return {
        "category": pair.category,
        "model": pair.model_id,
        "segment": pair.segment,
        "trial": pair.trial,
        "faces": pair.n_faces,
        "ambiguity": pair.ambiguity,
    }


# ------------------------------------------------------------------------ methods


class _Super4PCSProbe:
    """Wraps ``segxfer.super4pcs.super4pcs`` to record whether (and how long) it ran.

    ``align_clouds`` imports the function from its module at call time, so
    replacing the module attribute is seen there; the behaviour is unchanged.
    """

    def __init__(self):
        import segxfer.super4pcs as mod

        self.mod, self.original = mod, mod.super4pcs
        self.calls, self.seconds = 0, 0.0

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.original(*args, **kwargs)
        finally:
            self.calls += 1
            self.seconds += time.perf_counter() - start

    def install(self) -> None:
        self.mod.super4pcs = self

    def reset(self) -> None:
        self.calls, self.seconds = 0, 0.0


def timed_align(src, tgt, params, rng, probe: _Super4PCSProbe):
    """``align_clouds`` with wall and CPU time and whether Super4PCS ran inside it."""
    from segxfer.alignment import align_clouds

    probe.reset()
    c0, t0 = time.process_time(), time.perf_counter()
    al = align_clouds(src, tgt, params, rng)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return al, {
        "path": al.path,
        "s4pcs_ran": probe.calls > 0,
        "s4pcs_ms": 1e3 * probe.seconds,
        "ms": 1e3 * wall,
        "cpu_ms": 1e3 * cpu,
    }


def run_alignment(pair: RigidPair, params, rng, probe: _Super4PCSProbe) -> dict:
    from segxfer.alignment import score_map

    oracle = judge(pair, pair.oracle, score_map(pair.src, pair.tgt, pair.oracle, params.delta)[0])
    al, timing = timed_align(pair.src, pair.tgt, params, rng, probe)
    # Alignment.matrix is the affine map of Alignment.map_points (checked here).
    composite = al.matrix
    if not np.allclose(
        al.map_points(pair.vertices[:5]), pair.vertices[:5] @ composite[:3, :3].T + composite[:3, 3]
    ):
        raise AssertionError("Alignment.matrix differs from Alignment.map_points")
    return {
        **_pair_meta(pair),
        **judge(pair, composite, al.lcp),
        **timing,
        "oracle_outcome": oracle["outcome"],
        "oracle_rotation_deg": oracle["rotation_deg"],
        "oracle_max_error": oracle["max_error"],
    }


def run_super4pcs(pair: RigidPair, params, rng, probe: _Super4PCSProbe) -> dict:
    from segxfer.alignment import score_map

    c0, t0 = time.process_time(), time.perf_counter()
    res = probe.original(
        pair.src.points,
        pair.tgt.points,
        overlap=params.s4pcs_overlap,
        delta=params.s4pcs_delta,
        n_samples=params.s4pcs_samples,
        rng=rng,
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    T = _rigid4(res.R, res.t)
    composite = pair.tgt.whitening.inverse_matrix @ T @ pair.src.whitening.matrix
    lcp = score_map(pair.src, pair.tgt, composite, params.delta)[0]  # align_clouds' LCP
    return {
        **_pair_meta(pair),
        **judge(pair, composite, lcp),
        "s4pcs_lcp": res.lcp,
        "bases": res.n_bases_tried,
        "ms": 1e3 * wall,
        "cpu_ms": 1e3 * cpu,
    }


def run_open3d(pair: RigidPair, o3d, params, rng) -> dict:
    """RANSAC on FPFH features (Open3D), then point-to-plane ICP, in whitened space."""
    from segxfer.alignment import score_map

    reg = o3d.pipelines.registration
    voxel = 2.0 * pair.tgt.spacing

    def prep(cloud):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
        feat = reg.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=10 * voxel, max_nn=100)
        )
        return pc, feat

    c0, t0 = time.process_time(), time.perf_counter()
    (ps, fs), (pt, ft) = prep(pair.src), prep(pair.tgt)
    seed = int(rng.integers(2**31 - 1))
    o3d.utility.random.seed(seed)
    ransac = reg.registration_ransac_based_on_feature_matching(
        ps,
        pt,
        fs,
        ft,
        True,
        3 * voxel,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(3 * voxel),
        ],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    icp = reg.registration_icp(
        ps, pt, 0.5, ransac.transformation, reg.TransformationEstimationPointToPlane()
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    T = np.asarray(icp.transformation, dtype=np.float64).copy()
    T[:3, :3] = _polar_rotation(T[:3, :3])
    composite = pair.tgt.whitening.inverse_matrix @ T @ pair.src.whitening.matrix
    lcp = score_map(pair.src, pair.tgt, composite, params.delta)[0]
    return {
        **_pair_meta(pair),
        **judge(pair, composite, lcp),
        "ms": 1e3 * wall,
        "cpu_ms": 1e3 * cpu,
    }


# ----------------------------------------------------------------- cross-mesh pairs


def cross_pairs(data: CategoryData, sources: list[int], seed: int) -> tuple[list, str]:
    """(source mesh, segment, target mesh, segment) tuples and how they were paired."""
    try:
        from segxfer.clustering import cluster_segments
    except ImportError:
        cluster_segments = None
    counts = [len(d) for d in data.descriptors]
    mesh_index = np.repeat(np.arange(len(counts)), counts)
    seg_index = np.concatenate([np.arange(c) for c in counts])
    pairs = []
    if cluster_segments is not None:
        X = np.concatenate(data.descriptors)
        labels = np.asarray(cluster_segments(X, mesh_index=mesh_index, seed=seed).labels)
        for i in sources:
            for row in np.flatnonzero(mesh_index == i):
                for other in np.flatnonzero((labels == labels[row]) & (mesh_index != i)):
                    pairs.append(
                        (i, int(seg_index[row]), int(mesh_index[other]), int(seg_index[other]))
                    )
        return pairs, f"same cluster (cluster_segments, {len(np.unique(labels))} clusters)"
    from segxfer.d2 import d2_distance_matrix

    for i in sources:
        for m in range(len(counts)):
            if m == i:
                continue
            d = d2_distance_matrix(data.d2[i], data.eigenvalues[i], data.d2[m], data.eigenvalues[m])
            for j in range(counts[i]):
                pairs.append((i, j, m, int(np.argmin(d[j]))))
    return pairs, "nearest D2 segment on each other mesh (segxfer.clustering absent)"


# ------------------------------------------------------------------------ reporting


def _q(values, q) -> float | None:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    return float(np.percentile(v, q)) if len(v) else None


def _fmt(x, digits=1) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "—"
    return f"{x:.{digits}f}"


def _share(x: float | None) -> str:
    return "—" if x is None else f"{100.0 * x:.1f} %"


def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:.1f} %" if n else "—"


def accuracy_rows(rows: list[dict], cats: list[str]) -> list[dict]:
    out = []
    for cat in [*cats, "all"]:
        sel = [r for r in rows if cat == "all" or r["category"] == cat]
        if not sel:
            continue
        n = len(sel)
        ok = sum(r["outcome"] == "ok" for r in sel)
        sym = sum(r["outcome"] == "symmetric" for r in sel)
        segs = {(r["category"], r["model"], r["segment"]) for r in sel}
        sym_segs = {
            (r["category"], r["model"], r["segment"]) for r in sel if r["outcome"] == "symmetric"
        }
        nonsym = [r for r in sel if (r["category"], r["model"], r["segment"]) not in sym_segs]
        good = [r for r in sel if r["outcome"] == "ok"]
        out.append(
            {
                "category": cat,
                "segments": len(segs),
                "symmetric_segments": len(sym_segs),
                "trials": n,
                "ok": ok,
                "symmetric": sym,
                "fail": n - ok - sym,
                "near_miss": sum(r["near_miss"] for r in sel),
                "equal_lcp_fail": sum(r["equal_lcp_fail"] for r in sel),
                "success_all": ok / n,
                "success_excluding_symmetric_outcomes": ok / (n - sym) if n > sym else None,
                "nonsymmetric_segment_trials": len(nonsym),
                "success_nonsymmetric_segments": sum(r["outcome"] == "ok" for r in nonsym)
                / len(nonsym)
                if nonsym
                else None,
                "within_2deg": sum(r["rotation_deg"] <= MAX_ROTATION_DEG for r in sel) / n,
                "within_1pct": sum(r["max_error"] <= MAX_ERROR_FRACTION for r in sel) / n,
                "rot_median_ok": _q([r["rotation_deg"] for r in good], 50),
                "rot_p95_ok": _q([r["rotation_deg"] for r in good], 95),
                "err_median_ok": _q([100 * r["max_error"] for r in good], 50),
                "err_p95_ok": _q([100 * r["max_error"] for r in good], 95),
                "trans_p95_ok": _q([100 * r["translation_error"] for r in good], 95),
                "oracle_ok": sum(r.get("oracle_outcome") == "ok" for r in sel),
                "oracle_symmetric": sum(r.get("oracle_outcome") == "symmetric" for r in sel),
            }
        )
    return out


def accuracy_table(acc: list[dict]) -> str:
    lines = [
        "| category | segments (sym.) | trials | ok / symmetric / fail (near misses, equal LCP) | success, all | "
        "success, excl. symmetric outcomes | success, non-symmetric segments | ≤ 2° | "
        "max err ≤ 1 % | rot. err ° of ok (median / p95) | max vertex err % of ok (median / p95) "
        "| centroid err % p95 | oracle, refined from the true pose: ok / symmetric / fail (success all, "
        "excl. symmetric) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in acc:
        lines.append(
            f"| {a['category']} | {a['segments']} ({a['symmetric_segments']}) | {a['trials']} | "
            f"{a['ok']} / {a['symmetric']} / {a['fail']} ({a['near_miss']}, {a['equal_lcp_fail']}) | "
            f"{100 * a['success_all']:.1f} % | "
            f"{_share(a['success_excluding_symmetric_outcomes'])} | "
            f"{_share(a['success_nonsymmetric_segments'])} ({a['nonsymmetric_segment_trials']} trials) | "
            f"{100 * a['within_2deg']:.1f} % | {100 * a['within_1pct']:.1f} % | "
            f"{_fmt(a['rot_median_ok'], 2)} / {_fmt(a['rot_p95_ok'], 2)} | "
            f"{_fmt(a['err_median_ok'], 2)} / {_fmt(a['err_p95_ok'], 2)} | "
            f"{_fmt(a['trans_p95_ok'], 2)} | "
            f"{a['oracle_ok']} / {a['oracle_symmetric']} / {a['trials'] - a['oracle_ok'] - a['oracle_symmetric']} "
            f"({_pct(a['oracle_ok'], a['trials'])}, {_pct(a['oracle_ok'], a['trials'] - a['oracle_symmetric'])}) |"
        )
    return "\n".join(lines)


def _accept_lcp() -> float:
    from segxfer.alignment import AlignmentParams

    return AlignmentParams().accept_lcp


def timing_row(label: str, rows: list[dict], total: int | None = None) -> dict:
    n = len(rows)
    paths = [r["path"] for r in rows]
    lcp = [r["lcp"] for r in rows]
    ms = [r["ms"] for r in rows]
    frame_only = [r["ms"] for r in rows if not r["s4pcs_ran"]]
    with_s4 = [r["ms"] for r in rows if r["s4pcs_ran"]]
    return {
        "pairs": label,
        "n": n,
        "of": total,
        "frame": paths.count("frame"),
        "super4pcs": paths.count("super4pcs"),
        "none": paths.count("none"),
        "s4pcs_ran": len(with_s4),
        "median_ms": _q(ms, 50),
        "p95_ms": _q(ms, 95),
        "max_ms": _q(ms, 100),
        "median_cpu_ms": _q([r["cpu_ms"] for r in rows], 50),
        "p95_cpu_ms": _q([r["cpu_ms"] for r in rows], 95),
        "median_ms_frame_only": _q(frame_only, 50),
        "p95_ms_frame_only": _q(frame_only, 95),
        "median_ms_s4pcs_ran": _q(with_s4, 50),
        "p95_ms_s4pcs_ran": _q(with_s4, 95),
        "s4pcs_time_share": sum(r["s4pcs_ms"] for r in rows) / sum(ms) if n else None,
        "lcp_min": _q(lcp, 0),
        "lcp_p5": _q(lcp, 5),
        "lcp_p25": _q(lcp, 25),
        "lcp_median": _q(lcp, 50),
        "lcp_p75": _q(lcp, 75),
        "lcp_below_accept": sum(x < _accept_lcp() for x in lcp),
    }


def timing_table(trows: list[dict]) -> str:
    lines = [
        "| pairs | n | result path: frame / Super4PCS / none | Super4PCS ran | wall ms median / p95 / max "
        "| CPU ms median / p95 | ms, frame only: median / p95 | ms, Super4PCS ran: median / p95 "
        "| time in Super4PCS | LCP min / p5 / p25 / median / p75 | LCP < accept_lcp |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in trows:
        n = t["n"]
        count = f"{n} of {t['of']}" if t["of"] is not None else f"{n}"
        share = None if t["s4pcs_time_share"] is None else 100 * t["s4pcs_time_share"]
        lines.append(
            f"| {t['pairs']} | {count} | {_pct(t['frame'], n)} / {_pct(t['super4pcs'], n)} / "
            f"{_pct(t['none'], n)} | {_pct(t['s4pcs_ran'], n)} | {_fmt(t['median_ms'])} / "
            f"{_fmt(t['p95_ms'])} / {_fmt(t['max_ms'])} | {_fmt(t['median_cpu_ms'])} / "
            f"{_fmt(t['p95_cpu_ms'])} | {_fmt(t['median_ms_frame_only'])} / "
            f"{_fmt(t['p95_ms_frame_only'])} | {_fmt(t['median_ms_s4pcs_ran'])} / "
            f"{_fmt(t['p95_ms_s4pcs_ran'])} | {_fmt(share, 0)} % | {_fmt(t['lcp_min'], 3)} / "
            f"{_fmt(t['lcp_p5'], 3)} / {_fmt(t['lcp_p25'], 3)} / {_fmt(t['lcp_median'], 3)} / "
            f"{_fmt(t['lcp_p75'], 3)} | {_pct(t['lcp_below_accept'], n)} |"
        )
    return "\n".join(lines)


def method_table(name: str, rows: list[dict], cats: list[str]) -> str:
    lines = [
        f"| category | trials | ok / symmetric / fail (near misses, equal LCP) | success, all | success, excl. symmetric "
        f"| {name} wall ms median / p95 / max | CPU ms median |",
        "|---|---|---|---|---|---|---|",
    ]
    for cat in [*cats, "all"]:
        sel = [r for r in rows if cat == "all" or r["category"] == cat]
        if not sel:
            continue
        n = len(sel)
        ok = sum(r["outcome"] == "ok" for r in sel)
        sym = sum(r["outcome"] == "symmetric" for r in sel)
        ms = [r["ms"] for r in sel]
        lines.append(
            f"| {cat} | {n} | {ok} / {sym} / {n - ok - sym} ({sum(r['near_miss'] for r in sel)}, "
            f"{sum(r['equal_lcp_fail'] for r in sel)}) | "
            f"{_pct(ok, n)} | {_pct(ok, n - sym)} | "
            f"{_fmt(_q(ms, 50))} / {_fmt(_q(ms, 95))} / {_fmt(_q(ms, 100))} | "
            f"{_fmt(_q([r['cpu_ms'] for r in sel], 50))} |"
        )
    return "\n".join(lines)


def failure_lines(rows: list[dict], kind: str, limit: int = 40) -> list[str]:
    bad = [r for r in rows if r["outcome"] != "ok"]
    out = []
    for r in sorted(bad, key=lambda r: (r["outcome"], r["category"], r["model"], r["segment"]))[
        :limit
    ]:
        out.append(
            f"  - {kind} {r['outcome']}: {r['category']} {r['model']} seg {r['segment']} "
            f"trial {r['trial']} ({r['faces']} faces, ambiguity {r['ambiguity']:.2f}): "
            f"rot {r['rotation_deg']:.1f}°, max err {100 * r['max_error']:.1f} %, "
            f"off-surface {100 * r['surface_distance']:.1f} %, "
            f"LCP {r['lcp']:.3f} vs true {r['true_lcp']:.3f}"
            + (f", path {r['path']}" if "path" in r else "")
            + f", {r['ms']:.0f} ms"
        )
    if len(bad) > limit:
        out.append(f"  - ... {len(bad) - limit} more (see --json)")
    return out


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--psb", default=None, help="PSB root (off/ and seg/Benchmark/)")
    parser.add_argument("--categories", default=",".join(CATEGORIES))
    parser.add_argument(
        "--meshes-per-category",
        type=int,
        default=3,
        help="source meshes per category, spread over its 20 (default 3)",
    )
    parser.add_argument(
        "--trials", type=int, default=3, help="random motions per segment (default 3)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--segments",
        choices=("segxfer", "human"),
        default="segxfer",
        help="segments of parts 1 and 3: segxfer's segmentation or the first human one",
    )
    parser.add_argument("--points", type=int, default=2000, help="samples per cloud (default 2000)")
    parser.add_argument(
        "--noise",
        type=float,
        default=0.01,
        help="noise sigma, fraction of the segment's bbox diagonal (default 0.01)",
    )
    parser.add_argument(
        "--noise-mode",
        choices=("samples", "vertices"),
        default="samples",
        help="add the noise to the target's samples before whitening (default; the "
        "whitening is the exact moved surface's) or to the moved mesh vertices "
        "before sampling",
    )
    parser.add_argument(
        "--jobs", type=int, default=2, help="processes for the segmentation (default 2)"
    )
    parser.add_argument(
        "--core", type=int, default=0, help="CPU the timing is pinned to (default 0)"
    )
    parser.add_argument(
        "--cache-dir",
        default="/tmp/segxfer-bench-registration",
        help="where segxfer's per-face labels are cached ('' to disable)",
    )
    parser.add_argument(
        "--cross-pairs",
        type=int,
        default=30,
        help="cross-mesh pairs per category, a random subset (default 30)",
    )
    parser.add_argument(
        "--cross-seconds",
        type=float,
        default=45.0,
        help="stop a category's cross-mesh pairs after this many seconds (default 45)",
    )
    parser.add_argument("--no-cross", action="store_true", help="skip the cross-mesh pairs")
    parser.add_argument("--no-super4pcs", action="store_true", help="skip Super4PCS alone")
    parser.add_argument(
        "--align-params",
        default="{}",
        help="AlignmentParams overrides as JSON, e.g. '{\"super4pcs\": false}'",
    )
    parser.add_argument("--json", default=None, help="write all figures to this file")
    args = parser.parse_args(argv)
    command = "python benchmarks/registration.py" + "".join(
        f" {shlex.quote(a)}" for a in (sys.argv[1:] if argv is None else argv)
    )

    from segxfer.datasets.psb import find_psb_root

    root = find_psb_root(args.psb)
    if root is None:
        where = args.psb or os.environ.get("SEGXFER_PSB_DIR") or "../shared/data/psb"
        print(f"skipped: PSB data not found at {where} (set --psb or SEGXFER_PSB_DIR)")
        return 0

    from segxfer.alignment import AlignmentParams, align_clouds, segment_cloud

    cats = [c for c in args.categories.split(",") if c]
    cache_dir = Path(args.cache_dir) if args.cache_dir else None
    params = AlignmentParams(**json.loads(args.align_params))
    load = {"start": os.getloadavg()}

    # ---- segment (several processes), before pinning to one core
    data: dict[str, CategoryData] = {}
    for cat in cats:
        t0 = time.perf_counter()
        data[cat] = load_category(
            root, cat, args.seed, args.jobs, cache_dir, args.segments == "human"
        )
        d = data[cat]
        how = (
            "cached labels"
            if d.segmentation_seconds is None
            else f"segmented in {d.segmentation_seconds:.1f} s"
        )
        print(
            f"# {cat}: {len(d.meshes)} meshes, {np.mean([len(x) for x in d.descriptors]):.2f} "
            f"segxfer segments/mesh, {how} ({time.perf_counter() - t0:.1f} s)",
            file=sys.stderr,
            flush=True,
        )

    pinned = None
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {args.core})
            pinned = sorted(os.sched_getaffinity(0))
        except OSError as exc:
            print(f"# could not pin to core {args.core}: {exc}", file=sys.stderr)
    load["after_segmentation"] = os.getloadavg()

    # ---- 1. rigid-motion pairs (clouds built beforehand)
    pairs: list[RigidPair] = []
    sources = {
        cat: source_mesh_indices(len(data[cat].meshes), args.meshes_per_category) for cat in cats
    }
    t_build = time.perf_counter()
    for ci, cat in enumerate(cats):
        d = data[cat]
        for i in sources[cat]:
            if args.segments == "human":
                lab = d.human[i]
                if lab is None:
                    continue
            else:
                lab = d.labels[i]
            for j, s in enumerate(np.unique(lab)):
                face_ids = np.flatnonzero(lab == s)
                for trial in range(args.trials):
                    rng = np.random.default_rng([args.seed, 0, ci, i, j, trial])
                    pairs.append(
                        make_rigid_pair(
                            d.meshes[i],
                            face_ids,
                            rng,
                            args.points,
                            args.noise,
                            args.noise_mode,
                            params,
                            (cat, d.model_ids[i], j, trial),
                        )
                    )
    print(
        f"# {len(pairs)} rigid-motion pairs built in {time.perf_counter() - t_build:.1f} s",
        file=sys.stderr,
        flush=True,
    )

    probe = _Super4PCSProbe()
    probe.install()
    # warm-up (imports, first small_gicp call) outside the timing
    align_clouds(pairs[0].src, pairs[0].tgt, params, np.random.default_rng(0))

    def pair_rng(tag: int, p: RigidPair) -> np.random.Generator:
        return np.random.default_rng(
            [args.seed, tag, cats.index(p.category), p.model_id, p.segment, p.trial]
        )

    t_run = time.perf_counter()
    rigid_rows = [run_alignment(p, params, pair_rng(1, p), probe) for p in pairs]
    print(
        f"# align_clouds on rigid pairs: {time.perf_counter() - t_run:.1f} s",
        file=sys.stderr,
        flush=True,
    )
    load["after_rigid"] = os.getloadavg()

    # ---- 3. Super4PCS alone on the same pairs
    s4_rows: list[dict] = []
    if not args.no_super4pcs:
        t_run = time.perf_counter()
        s4_rows = [run_super4pcs(p, params, pair_rng(2, p), probe) for p in pairs]
        print(
            f"# super4pcs on rigid pairs: {time.perf_counter() - t_run:.1f} s",
            file=sys.stderr,
            flush=True,
        )

    # ---- 4. Open3D, when importable
    o3d_rows: list[dict] = []
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    if o3d is not None:
        t_run = time.perf_counter()
        o3d_rows = [run_open3d(p, o3d, params, pair_rng(3, p)) for p in pairs]
        print(
            f"# open3d on rigid pairs: {time.perf_counter() - t_run:.1f} s",
            file=sys.stderr,
            flush=True,
        )

    # ---- 2b. cross-mesh pairs
    cross_rows: list[dict] = []
    pairing: dict[str, str] = {}
    cross_counts: dict[str, tuple[int, int]] = {}
    if not args.no_cross:
        for ci, cat in enumerate(cats):
            d = data[cat]
            plist, pairing[cat] = cross_pairs(d, sources[cat], args.seed)
            n_all = len(plist)
            order = np.random.default_rng([args.seed, 6, ci]).permutation(n_all)
            plist = [plist[k] for k in order[: args.cross_pairs]]
            needed = {(a, b) for a, b, _, _ in plist} | {(c, e) for _, _, c, e in plist}
            clouds = {}
            t_build = time.perf_counter()
            for m, s in sorted(needed):
                face_ids = np.flatnonzero(d.labels[m] == s)
                rng = np.random.default_rng([args.seed, 4, ci, m, s])
                clouds[m, s] = segment_cloud(
                    d.meshes[m].vertices, d.meshes[m].faces, face_ids, rng, args.points
                )
            t_build = time.perf_counter() - t_build
            t_run = time.perf_counter()
            done = 0
            for a, b, c, e in plist:
                if time.perf_counter() - t_run > args.cross_seconds:
                    break
                rng = np.random.default_rng([args.seed, 5, ci, a, b, c, e])
                al, timing = timed_align(clouds[a, b], clouds[c, e], params, rng, probe)
                cross_rows.append(
                    {
                        "category": cat,
                        "source": d.model_ids[a],
                        "source_segment": b,
                        "target": d.model_ids[c],
                        "target_segment": e,
                        "lcp": al.lcp,
                        "rms": al.rms,
                        **timing,
                    }
                )
                done += 1
            cross_counts[cat] = (done, n_all)
            print(
                f"# {cat}: {done} of {n_all} cross-mesh pairs ({pairing[cat]}), {len(clouds)} "
                f"clouds built in {t_build:.1f} s, aligned in {time.perf_counter() - t_run:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    load["end"] = os.getloadavg()

    # ---- report
    import numpy
    import scipy

    acc = accuracy_rows(rigid_rows, cats)
    trows = [timing_row(f"rigid, {c}", [r for r in rigid_rows if r["category"] == c]) for c in cats]
    trows.append(timing_row("**rigid, all**", rigid_rows))
    if cross_rows:
        trows += [
            timing_row(
                f"cross-mesh, {c}",
                [r for r in cross_rows if r["category"] == c],
                cross_counts[c][1],
            )
            for c in cats
        ]
        trows.append(
            timing_row("**cross-mesh, all**", cross_rows, sum(v[1] for v in cross_counts.values()))
        )
    src_desc = ", ".join(f"{c} {[data[c].model_ids[i] for i in sources[c]]}" for c in cats)
    seg_desc = (
        f"segxfer's segmentation (segment_category, SegmentationParams(), seed {args.seed})"
        if args.segments == "segxfer"
        else "the first human segmentation"
    )

    def la(x):
        return "/".join(f"{v:.2f}" for v in x)

    print(
        f"date: {time.strftime('%Y-%m-%d %H:%M')}; machine: {platform.machine()}, {os.cpu_count()} "
        f"cores, Python {platform.python_version()}, numpy {numpy.__version__}, scipy "
        f"{scipy.__version__}; command: `{command}`"
    )
    print(
        f"load average (1/5/15 min): start {la(load['start'])}, before timing "
        f"{la(load['after_segmentation'])}, after rigid pairs {la(load['after_rigid'])}, "
        f"end {la(load['end'])}; timing pinned to CPU {pinned if pinned else 'not pinned'}, "
        f"OMP/OPENBLAS/MKL threads 1\n"
    )
    print(
        f"Segments: {seg_desc}; source meshes: {src_desc}. Clouds: {args.points} area-weighted "
        f"samples each. Rigid-motion target: the segment moved by a uniform random rotation and a "
        f"translation up to its size, resampled independently, Gaussian noise sigma = "
        f"{100 * args.noise:g} % of the segment's bounding-box diagonal added "
        + (
            "to the target's samples before whitening (the whitening is the exact moved surface's)"
            if args.noise_mode == "samples"
            else "to the moved mesh vertices before sampling"
        )
        + f". Success (ok): rotation of the composite map's polar factor within "
        f"{MAX_ROTATION_DEG:g}° and max vertex error (composite map of the noise-free vertices vs "
        f"their true images) within {100 * MAX_ERROR_FRACTION:g} % of the segment's size. "
        f"Symmetric: not ok, but every mapped vertex lies within {100 * MAX_ERROR_FRACTION:g} % of "
        f"size of the true moved surface and the LCP is ≥ the true pose's (ICP-refined) − "
        f"{SYMMETRY_LCP_TOL}: an equally good pose; a segment is symmetric when any of its trials "
        f"is. Near miss: a failure within {NEAR_MISS_DEG:g}° (accuracy, not a wrong pose); equal LCP: "
        f"a failure the LCP cannot tell from the true pose (≥ its LCP − {SYMMETRY_LCP_TOL}). Oracle: "
        f"align_clouds' own refinement (refine_map, then polish_map) started from the true pose and "
        f"judged the same way: what the refinement can reach on this noise with a perfect start.\n"
    )
    print("**1. Recovery of a known rigid motion, `align_clouds(src, tgt, AlignmentParams())`**\n")
    print(accuracy_table(acc) + "\n")
    print("**2. Time of one `align_clouds` call (clouds built beforehand, one core)**\n")
    if cross_rows:
        print(
            "Cross-mesh pairs (each segment of the source meshes against every segment of the "
            "other meshes of its category it is paired with; a random subset, at most "
            f"{args.cross_pairs} pairs or {args.cross_seconds:g} s per category; no ground truth, "
            "so time and LCP only): " + "; ".join(f"{c}: {pairing[c]}" for c in cats) + ".\n"
        )
    print(timing_table(trows) + "\n")
    if s4_rows:
        print(
            "**3. Super4PCS alone, `super4pcs(src.points, tgt.points)` (defaults = AlignmentParams' "
            "s4pcs settings; its own trimmed ICP, no small_gicp refinement), same pairs**\n"
        )
        print(method_table("super4pcs", s4_rows, cats) + "\n")
    if o3d_rows:
        print(
            "**4. Open3D RANSAC + FPFH, then point-to-plane ICP (whitened clouds), same pairs**\n"
        )
        print(method_table("open3d", o3d_rows, cats) + "\n")
    else:
        print("**4. Open3D RANSAC + FPFH**: not run, open3d is not installed.\n")

    tot = acc[-1]
    t_r = next(t for t in trows if t["pairs"] == "**rigid, all**")
    t_c = next((t for t in trows if t["pairs"] == "**cross-mesh, all**"), None)
    print("| target | measured | |\n|---|---|---|")
    sn = tot["success_nonsymmetric_segments"]
    print(
        f"| ≥ 99 % within 2° and 1 % of size | all trials {100 * tot['success_all']:.1f} %; "
        f"non-symmetric segments {_share(sn)} ({tot['nonsymmetric_segment_trials']} trials) | "
        f"{'met' if sn is not None and sn >= 0.99 else 'not met'} |"
    )
    for label, t in (("rigid pairs", t_r), ("cross-mesh pairs", t_c)):
        if t is None:
            continue
        print(
            f"| median ≤ 30 ms, p95 ≤ 100 ms ({label}) | median {_fmt(t['median_ms'])} ms, p95 "
            f"{_fmt(t['p95_ms'])} ms (CPU {_fmt(t['median_cpu_ms'])} / {_fmt(t['p95_cpu_ms'])}) | "
            f"{'met' if t['median_ms'] <= 30 and t['p95_ms'] <= 100 else 'not met'} |"
        )
    print()
    lines = failure_lines(rigid_rows, "align_clouds")
    if s4_rows:
        lines += failure_lines(s4_rows, "super4pcs", limit=20)
    if lines:
        print("Not-ok trials:")
        print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "command": command,
                    "load": load,
                    "pinned": pinned,
                    "segments": args.segments,
                    "accuracy": acc,
                    "timing": trows,
                    "rigid": rigid_rows,
                    "super4pcs": s4_rows,
                    "open3d": o3d_rows,
                    "cross": cross_rows,
                    "pairing": pairing,
                },
                indent=1,
                default=float,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
