"""One cup's handle grasp, every cup's handle: the PSB cups through the real service.

Issue 11's service target. The 20 PSB cups are uploaded in one request to a new
category (``physical_size`` 0.12 m) of a real uvicorn process with its in-process
worker (SQLite in a temporary directory), and segmented and clustered by its jobs.
Grasps on the handle of the source cup (``--source``, default model 21) are then
added through ``POST /v1/meshes/{id}/grasps`` with ``propagate=true``: antipodal
grasps sampled offline on the stored mesh (metres, as the service holds it), kept
when both contacts lie on the cup's human-labelled handle (the smaller part of its
two-part human segmentations, by majority: :func:`segxfer.evaluate.minor_part_of_two`),
up to ``--grasps`` of them, the most robust first.

For every other cup with such a ground-truth handle the benchmark reads, through
the API, every grasp transferred from each source and counts the cup as *reached*
when one of them has both contacts on its human-labelled handle. Printed: per
source grasp the cups reached, the union over the sources, and for each cup not
reached what its transfers did (on the body, failed with a reason, a fallback).

    python benchmarks/service_cups.py
    python benchmarks/service_cups.py --grasps 1 --json cups.json

The data is read from ``--psb``, ``$SEGXFER_PSB_DIR`` or ``../shared/data/psb``;
without it the script says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.api import _run_seconds, _wait_job, server, sqlite_service_env
from benchmarks.correct_part import psb_cups


def handle_grasps(
    vertices: np.ndarray, faces: np.ndarray, handle: np.ndarray, n: int, seed: int
) -> list[dict]:
    """Up to ``n`` grasp specs with both contacts on ``handle`` faces, most robust first.

    ``vertices (v, 3) float64`` in metres, ``faces (m, 3) int64``, ``handle (m,) bool``.
    """
    import trimesh

    from segxfer.grasp import GripperSpec
    from segxfer.robustness import grasp_robustness
    from segxfer.sampling import SamplerParams, sample_antipodal_grasps

    tm = trimesh.Trimesh(vertices, faces, process=False)
    found = sample_antipodal_grasps(tm, 400, GripperSpec(), SamplerParams(), seed=seed)
    on = [g for g in found.grasps if handle[g.c1.face] and handle[g.c2.face]]
    if not on:
        return []
    r = grasp_robustness(tm, on, GripperSpec(), seed=seed)
    order = np.argsort(-np.asarray(r), kind="stable")[:n]
    return [{"center": on[i].center.tolist(), "axis": on[i].axis.tolist()} for i in order]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--psb", type=Path, default=None)
    p.add_argument("--source", default="21", help="PSB model id of the source cup")
    p.add_argument("--grasps", type=int, default=3, help="handle grasps added on the source cup")
    p.add_argument("--physical-size", type=float, default=0.12)
    p.add_argument("--params", default="{}", help="extra category params, JSON (merged)")
    p.add_argument("--n-jobs", type=int, default=2, help="SEGXFER_N_JOBS of the worker")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    import httpx

    from segxfer.datasets.psb import find_psb_root, list_models
    from segxfer.io import load_mesh

    root = find_psb_root(args.psb)
    if root is None:
        print("skipped: PSB not found (--psb, $SEGXFER_PSB_DIR or ../shared/data/psb)")
        return
    _, truth, left_out = psb_cups(root)
    models = {str(m.model_id): m for m in list_models(root, "cup")}
    if args.source not in truth:
        raise SystemExit(f"cup {args.source} has no two-part human segmentation to find its handle")
    params = {"seed": args.seed, "physical_size": args.physical_size, **json.loads(args.params)}
    files = [
        ("files", (Path(m.mesh_path).name, Path(m.mesh_path).read_bytes(), "text/plain"))
        for m in models.values()
    ]
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        env = sqlite_service_env(Path(tmp), args.n_jobs)
        with server(env, worker=True) as base, httpx.Client(base_url=base, timeout=600) as client:
            cat = client.post("/v1/categories", json={"name": "cups", "params": params})
            cat.raise_for_status()
            cat_id = cat.json()["id"]
            up = client.post(f"/v1/categories/{cat_id}/meshes", files=files)
            up.raise_for_status()
            job = _wait_job(client, up.json()["jobs"][0]["id"], 1800)
            if job["status"] != "succeeded":
                raise SystemExit(f"segment_category {job['status']}: {job['error']}")
            mesh_of = {Path(m["name"]).stem: m for m in up.json()["meshes"]}
            src = mesh_of[args.source]
            stored = client.get(f"/v1/meshes/{src['id']}").json()
            m = load_mesh(
                client.get(f"/v1/meshes/{src['id']}/file").content, file_type=stored["format"]
            )
            specs = handle_grasps(
                np.asarray(m.vertices) * stored["scale"],
                np.asarray(m.faces),
                truth[args.source].astype(str) == "handle",
                args.grasps,
                args.seed,
            )
            if not specs:
                raise SystemExit(f"no antipodal grasp found on cup {args.source}'s handle")
            added = client.post(
                f"/v1/meshes/{src['id']}/grasps",
                json={"grasps": specs, "propagate": True, "labels": ["pour"]},
            )
            added.raise_for_status()
            prop = _wait_job(client, added.json()["job"]["id"], 1800)
            if prop["status"] != "succeeded":
                raise SystemExit(f"propagate_grasps {prop['status']}: {prop['error']}")
            sources = [g["id"] for g in added.json()["grasps"]]
            name_of = {m["id"]: name for name, m in mesh_of.items()}
            outcome: dict[int, dict[str, list]] = {}
            for gid in sources:
                per: dict[str, list] = {}
                for t in client.get(f"/v1/grasps/{gid}/transfers").json():
                    name = name_of[t["target_mesh_id"]]
                    entry = {
                        "method": t["method"],
                        "fallback": t["fallback"],
                        "reason": t["reason"],
                        "lcp": t["lcp"],
                        "repaired": t["repaired"],
                        "on_handle": None,
                    }
                    if t["result_grasp_id"] is not None and name in truth:
                        g = client.get(
                            f"/v1/grasps/{t['result_grasp_id']}", params={"provenance": "false"}
                        ).json()
                        faces = [c["face"] for c in g["contacts"]]
                        entry["on_handle"] = bool(all(truth[name][f] == "handle" for f in faces))
                    per.setdefault(name, []).append(entry)
                outcome[gid] = per
            seconds = {
                "segment_category": _run_seconds(job),
                "propagate_grasps": _run_seconds(prop),
                "wall": time.perf_counter() - start,
            }
    judged = sorted((n for n in truth if n != args.source), key=int)
    reached_by = {
        gid: {n for n in judged if any(e["on_handle"] for e in per.get(n, []))}
        for gid, per in outcome.items()
    }
    union = set().union(*reached_by.values())
    print(
        f"# PSB cups through the service — {time.strftime('%Y-%m-%d')}, {platform.node()}, "
        f"`python benchmarks/service_cups.py {' '.join(argv or sys.argv[1:])}`\n"
    )
    print(
        f"{len(sources)} handle grasps on cup {args.source}; {len(judged)} other cups with a "
        f"two-part human segmentation (left out: {', '.join(left_out) or 'none'}); "
        f"segment_category {seconds['segment_category']:.0f} s, propagation "
        f"{seconds['propagate_grasps']:.1f} s\n"
    )
    print("| source grasp | cups whose handle got it | via fallback |")
    print("|---|---|---|")
    for gid in sources:
        via = sum(
            1
            for n in reached_by[gid]
            if not any(e["on_handle"] and not e["fallback"] for e in outcome[gid].get(n, []))
        )
        print(f"| {gid} | {len(reached_by[gid])} of {len(judged)} | {via} |")
    print(f"| any of them | **{len(union)} of {len(judged)}** | |\n")
    for n in judged:
        if n in union:
            continue
        tries = [e for per in outcome.values() for e in per.get(n, [])]
        said = (
            ", ".join(
                ("on the body" if e["reason"] is None else e["reason"])
                + (" (fallback)" if e["fallback"] else "")
                for e in tries
            )
            or "no attempt"
        )
        print(f"- cup {n} not reached: {said}")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "sources": sources,
                    "outcome": {str(k): v for k, v in outcome.items()},
                    "reached": {str(k): sorted(v) for k, v in reached_by.items()},
                    "judged": judged,
                    "seconds": seconds,
                    "params": params,
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
