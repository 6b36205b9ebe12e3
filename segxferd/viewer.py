"""``segxfer view``: an interactive 3D view of a category in the browser.

A client of the REST API (everything is read through :class:`segxferd.client.Client`,
never from the database) that serves a `viser <https://viser.studio>`_ scene:

- every mesh of the category side by side in a grid, each face coloured by the
  cluster of its segment (one cluster, one colour on every mesh: a fixed palette
  indexed by the cluster's index) and the boundaries between segments drawn as lines;
- every grasp as a parallel-jaw gripper (two fingers and a palm) at its real width and
  pose, coloured by robustness (viridis: dark purple 0, yellow 1; grey unknown);
- filters by label, kind and minimum robustness (the API's own grasp query);
- a click on a gripper (or a pick in the grasp list) shows its record — robustness,
  confidence, labels — and its provenance: the source grasp and mesh, the segment
  pair, LCP, repaired or not; *Jump to source* highlights the source grasp and turns
  the camera to it;
- the transfers that failed onto each mesh, with their reasons, as a label above it.

viser runs its own web server (a websocket per browser tab), so the viewer is its own
process beside the API: :class:`Viewer` starts it, ``segxfer view CATEGORY`` runs one
until interrupted. It needs the ``viewer`` extra (``pip install 'segxfer[viewer]'``).
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import viser
import viser.transforms as vtf
from matplotlib import colormaps

from segxfer.grasp import GripperSpec, grasp_poses
from segxfer.io import load_mesh
from segxfer.transfer import FAILURE_REASONS
from segxferd.api.schemas import CategoryOut, GraspDetail, GraspOut, MeshOut, TransferOut
from segxferd.client import Client

__all__ = [
    "ANY",
    "MAX_GRASPS",
    "MAX_MESHES",
    "CategoryData",
    "MeshView",
    "Viewer",
    "boundary_edges",
    "cluster_color",
    "describe_grasp",
    "fetch_category",
    "grasp_pose",
    "grid_offsets",
    "gripper_glyph",
    "robustness_colors",
]

log = logging.getLogger(__name__)

#: Most meshes and grasps one view loads (the rest are left out, and the view says so).
MAX_MESHES = 64
MAX_GRASPS = 2000
#: Most failure reasons listed above one mesh (the GUI's panel lists them all).
MAX_FAILURE_LINES = 4

#: The "no filter" entry of the label and kind dropdowns.
ANY = "(any)"
KINDS = ("human", "sampled", "imported", "transferred")

#: Cluster colours, indexed by the cluster's index (Okabe-Ito and Tableau hues).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (86, 180, 233),
    (230, 159, 0),
    (0, 158, 115),
    (204, 121, 167),
    (240, 228, 66),
    (0, 114, 178),
    (213, 94, 0),
    (148, 103, 189),
    (140, 86, 75),
    (188, 189, 34),
    (23, 190, 207),
    (127, 127, 127),
)
UNCLUSTERED = (200, 200, 200)
BOUNDARY = (20, 20, 20)
UNKNOWN_ROBUSTNESS = (150, 150, 150)
SELECTED = (255, 0, 160)
SOURCE = (255, 120, 0)

#: Finger and palm thickness of the gripper glyph, metres.
FINGER_THICKNESS = 0.002


def cluster_color(index: int | None) -> tuple[int, int, int]:
    """The colour of the cluster with this index (grey for a segment in no cluster)."""
    return UNCLUSTERED if index is None else PALETTE[index % len(PALETTE)]


def robustness_colors(values: Sequence[float | None]) -> np.ndarray:
    """``(n, 3) uint8`` viridis colours of robustness in [0, 1]; grey where unknown."""
    cmap = colormaps["viridis"]
    out = np.empty((len(values), 3), dtype=np.uint8)
    for i, v in enumerate(values):
        if v is None or not math.isfinite(v):
            out[i] = UNKNOWN_ROBUSTNESS
        else:
            out[i] = np.round(np.asarray(cmap(min(max(v, 0.0), 1.0))[:3]) * 255)
    return out


def boundary_edges(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``(k, 2)`` vertex pairs of the edges between two faces of different segments.

    ``faces`` ``(f, 3)`` triangles, ``labels`` ``(f,)`` segment of each face. An edge
    is shared by two faces of a (manifold) mesh; it is a boundary when their labels
    differ.
    """
    faces = np.asarray(faces, dtype=np.int64)
    labels = np.asarray(labels)
    if labels.shape != (len(faces),):
        raise ValueError(f"labels: {labels.shape}, expected ({len(faces)},)")
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(faces)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, owner = edges[order], owner[order]
    same = np.all(edges[1:] == edges[:-1], axis=1)
    pairs = np.flatnonzero(same)
    differ = labels[owner[pairs]] != labels[owner[pairs + 1]]
    return edges[pairs[differ]]


def gripper_glyph(
    width: float, finger_depth: float, thickness: float = FINGER_THICKNESS
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a parallel-jaw gripper in its pose frame (metres).

    The frame is :data:`segxfer.grasp.POSE_CONVENTION`'s: ``x`` the closing axis, ``z``
    the approach. The fingers' inner faces are the contacts, at ``x = ±width/2``; they
    span ``z`` in ``[-finger_depth/2, finger_depth/2]``; the palm joins them behind
    (``z < -finger_depth/2``) and a stem leads back from it.
    """
    half, t, d = width / 2, thickness, finger_depth
    boxes = [  # (min corner, max corner)
        ((-half - t, -t, -d / 2), (-half, t, d / 2)),  # finger at c1
        ((half, -t, -d / 2), (half + t, t, d / 2)),  # finger at c2
        ((-half - t, -t, -d / 2 - t), (half + t, t, -d / 2)),  # palm
        ((-t / 2, -t / 2, -d - t), (t / 2, t / 2, -d / 2 - t)),  # stem
    ]
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = np.array([t for a, b, c, e in quads for t in ((a, b, c), (a, c, e))])
    vertices, faces = [], []
    for i, (lo, hi) in enumerate(boxes):
        lo_, hi_ = np.asarray(lo), np.asarray(hi)
        vertices.append(lo_ + cube * (hi_ - lo_))
        faces.append(tris + 8 * i)
    return np.concatenate(vertices), np.concatenate(faces)


def grasp_pose(grasp: GraspOut) -> np.ndarray:
    """The grasp's 4x4 gripper pose in its mesh's frame (metres): the API's ``pose``
    when the record has one, else :func:`segxfer.grasp.grasp_poses` of its center and
    axis (the same convention)."""
    pose = getattr(grasp, "pose", None)
    if pose is not None:
        return np.asarray(pose, dtype=np.float64).reshape(4, 4)
    return grasp_poses([grasp.center], [grasp.axis])[0]


def grid_offsets(extents: Sequence[float], gap: float = 0.5) -> np.ndarray:
    """``(n, 3)`` positions of ``n`` meshes in a square grid on the ``xy`` plane, cells
    as wide as the largest extent plus ``gap`` of it, row after row."""
    n = len(extents)
    if n == 0:
        return np.zeros((0, 3))
    cell = max(max(extents), 1e-6) * (1 + gap)
    cols = math.ceil(math.sqrt(n))
    idx = np.arange(n)
    return np.column_stack([(idx % cols) * cell, -(idx // cols) * cell, np.zeros(n)])


# --------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class MeshView:
    """One mesh as the view draws it: stored triangles in metres (``vertices`` are the
    file's times the mesh's ``scale``), each face's segment index and each segment's
    cluster index, and where the grid puts it."""

    mesh: MeshOut
    vertices: np.ndarray
    faces: np.ndarray
    face_segments: np.ndarray | None
    segment_clusters: dict[int, int | None]
    offset: np.ndarray


@dataclass(frozen=True, eq=False)
class CategoryData:
    """What the view shows of a category, as the API answered it."""

    category: CategoryOut
    meshes: list[MeshView]
    grasps: dict[int, GraspOut]
    failures: dict[int, list[TransferOut]]  # target mesh id -> failed transfers onto it
    finger_depth: float
    omitted: dict[str, int] = field(default_factory=dict)  # meshes/grasps left out


def _mesh_view(api: Client, mesh: MeshOut, cluster_index: dict[int, int]) -> MeshView:
    stored = load_mesh(api.download(mesh.id), file_type=mesh.format, name=mesh.name)
    vertices = np.asarray(stored.vertices, dtype=np.float64) * mesh.scale
    faces = np.asarray(stored.faces, dtype=np.int64)
    face_segments, segment_clusters = None, {}
    if mesh.segmented:
        labels = np.asarray(api.segmentation(mesh.id).labels)
        if labels.shape == (len(faces),):
            face_segments = labels
            segment_clusters = {
                s.index: (None if s.cluster_id is None else cluster_index.get(s.cluster_id))
                for s in api.segments(mesh.id)
            }
        else:
            log.warning(
                "mesh %d: %d segment labels for %d faces; drawn unsegmented",
                mesh.id,
                len(labels),
                len(faces),
            )
    return MeshView(mesh, vertices, faces, face_segments, segment_clusters, np.zeros(3))


def fetch_category(
    api: Client,
    category_id: int,
    *,
    max_meshes: int = MAX_MESHES,
    max_grasps: int = MAX_GRASPS,
) -> CategoryData:
    """Read a category's meshes, segmentations, grasps (best first, at most
    ``max_grasps``) and the failed transfers of its original grasps from the API."""
    category = api.category(category_id)
    cluster_index = {c.id: c.index for c in api.clusters(category_id)}
    meshes, omitted = [], {}
    for i, mesh in enumerate(api.iter_meshes(category_id)):
        if i >= max_meshes:
            omitted["meshes"] = omitted.get("meshes", 0) + 1
            continue
        meshes.append(_mesh_view(api, mesh, cluster_index))
    extents = [float(np.ptp(m.vertices, axis=0).max()) for m in meshes]
    for view, offset in zip(meshes, grid_offsets(extents), strict=True):
        centre = (view.vertices.min(axis=0) + view.vertices.max(axis=0)) / 2
        object.__setattr__(view, "offset", offset - np.array([centre[0], centre[1], 0.0]))
    shown = {m.mesh.id for m in meshes}
    grasps: dict[int, GraspOut] = {}
    for g in api.iter_grasps(category_id=category_id, labels=True, limit=500):
        if g.mesh_id not in shown:
            continue
        if len(grasps) >= max_grasps:
            omitted["grasps"] = omitted.get("grasps", 0) + 1
            continue
        grasps[g.id] = g
    failures: dict[int, list[TransferOut]] = {}
    for g in grasps.values():
        if g.kind == "transferred":
            continue
        for t in api.grasp_transfers(g.id):
            if t.status == "failed" and t.target_mesh_id in shown:
                failures.setdefault(t.target_mesh_id, []).append(t)
    gripper = category.params.get("gripper") or {}
    depth = float(gripper.get("finger_depth", GripperSpec().finger_depth))
    return CategoryData(category, meshes, grasps, failures, depth, omitted)


# --------------------------------------------------------------------------- text


def _num(x: float | None, digits: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _reason(reason: str | None) -> str:
    if not reason:
        return "failed"
    return reason.replace("_", " ")


def describe_grasp(detail: GraspDetail) -> str:
    """Markdown of a grasp's record and provenance (the viewer's grasp panel)."""
    labels = ", ".join(detail.labels or []) or "none"
    lines = [
        f"### Grasp {detail.id}",
        f"- mesh {detail.mesh_id}, segment {detail.segment_id}, cluster {detail.cluster_id}",
        f"- kind **{detail.kind}**, width {_num(detail.width * 1000, 1)} mm",
        f"- robustness **{_num(detail.robustness, 2)}**, confidence {_num(detail.confidence, 2)}",
        f"- labels: {labels}",
    ]
    up = detail.provenance.up if detail.provenance else []
    if up:
        step = up[0]
        t = step.transfer
        lines += [
            "",
            "#### Transferred from",
            f"- source grasp **{step.grasp.id}** on mesh {step.grasp.mesh_id}",
            f"- segment pair {t.source_segment_id} → {t.target_segment_id} (segment ids)",
            f"- method {t.method}" + (f", fallback {t.fallback}" if t.fallback else ""),
            f"- LCP {_num(t.lcp)}, RMS {_num(t.rms, 4)}",
            f"- repaired: {'yes' if t.repaired else 'no'}",
        ]
        if len(up) > 1:
            lines.append(f"- original: grasp {up[-1].grasp.id} on mesh {up[-1].grasp.mesh_id}")
    else:
        lines += ["", "An original grasp (no source)."]
    down = detail.provenance.down if detail.provenance else []
    if down:
        lines.append(f"- transferred to {len(down)} grasp(s)")
    return "\n".join(lines)


def describe_failures(failures: Iterable[TransferOut], limit: int = MAX_FAILURE_LINES) -> str:
    """One line per failed transfer onto a mesh: source grasp and reason."""
    failures = list(failures)
    lines = [f"grasp {t.source_grasp_id}: {_reason(t.reason)}" for t in failures[:limit]]
    if len(failures) > limit:
        lines.append(f"… {len(failures) - limit} more")
    return "\n".join(lines)


# --------------------------------------------------------------------------- viewer


class Viewer:
    """A viser server showing one category, read through ``api``.

    ``host``/``port``: where viser listens (it takes the next free port when ``port``
    is taken; :attr:`url` says which). Call :meth:`stop` to shut it down.
    """

    def __init__(
        self,
        api: Client,
        category_id: int,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        max_meshes: int = MAX_MESHES,
        max_grasps: int = MAX_GRASPS,
    ) -> None:
        self.api = api
        self.category_id = int(category_id)
        self.data = fetch_category(
            api, self.category_id, max_meshes=max_meshes, max_grasps=max_grasps
        )
        self._lock = threading.RLock()
        self._selected: int | None = None
        self._source: int | None = None
        self._handles: dict[int, viser.MeshHandle] = {}
        self._colors = dict(
            zip(
                self.data.grasps,
                robustness_colors([g.robustness for g in self.data.grasps.values()]),
                strict=True,
            )
        )
        self.server = viser.ViserServer(host=host, port=port, label="segxfer", verbose=False)
        self.host = host
        self.server.scene.set_up_direction("+z")
        # no share button: it would tunnel the view through viser's public relay
        self.server.gui.configure_theme(show_share_button=False)
        self._build_scene()
        self._build_gui()
        self._frame_all()
        log.info(
            "viewer of category %d (%s): %d meshes, %d grasps at %s",
            self.category_id,
            self.data.category.name,
            len(self.data.meshes),
            len(self.data.grasps),
            self.url,
        )

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.server.get_port()}"

    def stop(self) -> None:
        self.server.stop()

    # ------------------------------------------------------------------ scene

    def _mesh_of(self, mesh_id: int) -> MeshView:
        return next(m for m in self.data.meshes if m.mesh.id == mesh_id)

    def _build_scene(self) -> None:
        scene = self.server.scene
        for view in self.data.meshes:
            root = f"/mesh_{view.mesh.id}"
            scene.add_frame(root, position=view.offset, show_axes=False)
            self._add_faces(root, view)
            top = view.vertices.max(axis=0)
            centre = (view.vertices.min(axis=0) + top) / 2
            failures = self.data.failures.get(view.mesh.id, [])
            text = f"{view.mesh.name} (mesh {view.mesh.id})"
            if failures:
                text += "\nfailed transfers onto it:\n" + describe_failures(failures)
            scene.add_label(
                f"{root}/name", text, position=(centre[0], centre[1], top[2] * 1.15 + 0.01)
            )
        depth = self.data.finger_depth
        for gid, g in self.data.grasps.items():
            pose = grasp_pose(g)
            vertices, faces = gripper_glyph(g.width, depth)
            handle = scene.add_mesh_simple(
                f"/mesh_{g.mesh_id}/grasps/grasp_{gid}",
                vertices,
                faces,
                color=tuple(int(c) for c in self._colors[gid]),
                wxyz=vtf.SO3.from_matrix(pose[:3, :3]).wxyz,
                position=pose[:3, 3],
                flat_shading=True,
            )
            handle.on_click(lambda event, gid=gid: self.select(gid))
            self._handles[gid] = handle

    def _add_faces(self, root: str, view: MeshView) -> None:
        scene = self.server.scene
        if view.face_segments is None:
            scene.add_mesh_simple(f"{root}/surface", view.vertices, view.faces, color=UNCLUSTERED)
            return
        for index in np.unique(view.face_segments):
            sub = view.faces[view.face_segments == index]
            used, local = np.unique(sub, return_inverse=True)
            color = cluster_color(view.segment_clusters.get(int(index)))
            scene.add_mesh_simple(
                f"{root}/segment_{int(index)}",
                view.vertices[used],
                local.reshape(-1, 3),
                color=color,
                side="double",
            )
        edges = boundary_edges(view.faces, view.face_segments)
        if len(edges):
            scene.add_line_segments(
                f"{root}/boundaries",
                view.vertices[edges].astype(np.float32),
                BOUNDARY,
                thickness=2.0,
                thickness_units="screen",
            )

    def world_position(self, grasp_id: int) -> np.ndarray:
        """Where the grasp's center is in the scene (its mesh's grid offset added)."""
        g = self.data.grasps[grasp_id]
        return np.asarray(g.center) + self._mesh_of(g.mesh_id).offset

    def _frame_all(self) -> None:
        lo = np.min([m.vertices.min(axis=0) + m.offset for m in self.data.meshes], axis=0)
        hi = np.max([m.vertices.max(axis=0) + m.offset for m in self.data.meshes], axis=0)
        centre, size = (lo + hi) / 2, float(np.max(hi - lo))
        self.server.initial_camera.look_at = centre
        self.server.initial_camera.position = centre + np.array([0.0, -0.9, 0.7]) * size
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def focus(self, grasp_id: int, distance: float = 0.03) -> None:
        """Turn every open tab's camera to a grasp: looking at its center along the
        closing axis, from ``distance`` outside the finger at the second contact (so the
        finger is what the middle of the view shows)."""
        g = self.data.grasps[grasp_id]
        pose = grasp_pose(g)
        target = self.world_position(grasp_id)
        eye = target + pose[:3, 0] * (g.width / 2 + distance)
        vertical = abs(pose[2, 0]) > 0.9  # looking up or down: the jaws' y axis is up
        up = pose[:3, 1] if vertical else np.array([0.0, 0.0, 1.0])
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.up_direction = up
                client.camera.position = eye  # first: setting it keeps the orientation
                client.camera.look_at = target

    # ------------------------------------------------------------------ gui

    def _build_gui(self) -> None:
        gui = self.server.gui
        d = self.data
        gui.add_markdown(
            f"**{d.category.name}** (category {d.category.id}, {d.category.status}): "
            f"{len(d.meshes)} meshes, {len(d.grasps)} grasps"
            + "".join(f"; {n} {what} left out" for what, n in d.omitted.items())
            + ". Faces by cluster, grippers by robustness (purple 0 → yellow 1)."
        )
        labels = sorted({name for g in d.grasps.values() for name in g.labels or []})
        with gui.add_folder("Filters"):
            self._label = gui.add_dropdown("Label", (ANY, *labels), initial_value=ANY)
            self._kind = gui.add_dropdown("Kind", (ANY, *KINDS), initial_value=ANY)
            self._min_r = gui.add_slider(
                "Min robustness", min=0.0, max=1.0, step=0.05, initial_value=0.0
            )
            self._shown = gui.add_markdown("")
        with gui.add_folder("Grasp"):
            self._pick = gui.add_dropdown("Select", (ANY, *self._options(d.grasps)))
            self._record = gui.add_markdown("Click a gripper to see its record.")
            self._jump = gui.add_button("Jump to source", disabled=True)
        failed = sum(len(v) for v in d.failures.values())
        with gui.add_folder("Transfer failures", expand_by_default=bool(failed)):
            gui.add_markdown(self._failures_markdown() if failed else "No transfer failed.")
        for control in (self._label, self._kind, self._min_r):
            control.on_update(lambda _event: self.apply_filters())
        self._pick.on_update(lambda _event: self._picked())
        self._jump.on_click(lambda _event: self.jump_to_source())
        self.apply_filters()

    def _options(self, grasps: Iterable[int]) -> list[str]:
        out = []
        for gid in grasps:
            g = self.data.grasps[gid]
            out.append(f"{gid}: mesh {g.mesh_id}, {g.kind}, r={_num(g.robustness, 2)}")
        return out

    def _failures_markdown(self) -> str:
        lines = []
        for view in self.data.meshes:
            failures = self.data.failures.get(view.mesh.id, [])
            if failures:
                lines.append(f"**{view.mesh.name}** (mesh {view.mesh.id})")
                lines += [
                    f"- grasp {t.source_grasp_id}: {_reason(t.reason)} — "
                    f"{FAILURE_REASONS.get(t.reason or '', '')}"
                    for t in failures
                ]
        return "\n".join(lines)

    def apply_filters(self) -> set[int]:
        """Show the grasps the API's query matches with the GUI's filters; returns
        their ids."""
        label = None if self._label.value == ANY else self._label.value
        kind = None if self._kind.value == ANY else self._kind.value
        min_r = float(self._min_r.value) or None
        with self._lock:
            if label is None and kind is None and min_r is None:
                ids = set(self.data.grasps)
            else:
                ids = {
                    g.id
                    for g in self.api.iter_grasps(
                        category_id=self.category_id,
                        label=label,
                        kind=kind,
                        min_robustness=min_r,
                        limit=500,
                    )
                    if g.id in self.data.grasps
                }
            for gid, handle in self._handles.items():
                handle.visible = gid in ids
            self._shown.content = f"{len(ids)} of {len(self.data.grasps)} grasps shown"
            self._pick.options = (ANY, *self._options(g for g in self.data.grasps if g in ids))
        return ids

    def _picked(self) -> None:
        value = self._pick.value
        if value != ANY:
            self.select(int(value.split(":", 1)[0]))

    def _paint(self, gid: int | None, color: Sequence[int] | None) -> None:
        if gid is None or gid not in self._handles:
            return
        rgb = self._colors[gid] if color is None else color
        self._handles[gid].color = tuple(int(c) for c in rgb)

    def select(self, grasp_id: int) -> GraspDetail:
        """Show a grasp's record and provenance in the panel and highlight it."""
        detail = self.api.grasp(grasp_id)
        with self._lock:
            self._paint(self._source, None)
            self._paint(self._selected, None)
            self._selected, self._source = grasp_id, None
            self._paint(grasp_id, SELECTED)
            self._record.content = describe_grasp(detail)
            up = detail.provenance.up if detail.provenance else []
            self._jump.disabled = not up or up[0].grasp.id not in self.data.grasps
        log.info("grasp %d selected", grasp_id)
        return detail

    def jump_to_source(self) -> int | None:
        """Highlight the selected grasp's source and turn the camera to it; returns the
        source's id (None when nothing transferred is selected)."""
        with self._lock:
            if self._selected is None:
                return None
            parent = self.data.grasps[self._selected].parent_id
            if parent is None or parent not in self.data.grasps:
                return None
            self._paint(self._source, None)
            self._source = parent
            self._paint(parent, SOURCE)
            self._handles[parent].visible = True
        self.focus(parent, distance=0.15)
        return parent

    def serve_forever(self) -> None:
        """Block until interrupted (Ctrl-C), then stop the server."""
        stop = threading.Event()
        try:
            stop.wait()
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()
