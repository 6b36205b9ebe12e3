"""The Eqs. 2-4 merge loop three ways: pure Python, the C module, and a numba port.

Why segxfer compiles the loop in C rather than with numba (numba is not a dependency:
install it yourself to run this, ``pip install numba``). On the dual graph of one PSB
mesh (default: cup 24, 30,492 faces) down to 10 clusters:

    python benchmarks/agglomerate_numba.py
    python benchmarks/agglomerate_numba.py --model 355 --runs 5

* **first call in a new process**: what a fresh joblib or service worker pays. For
  numba: ``import numba`` plus the first call, once with an empty cache (the JIT
  compile) and ``--runs`` times with the cache ``cache=True`` wrote (a cache load);
  for the C module its import plus the first call; for Python the first call.
* **warm**: median of ``--runs`` further calls in one process.

The numba port below is the reference loop of ``segxfer.hierarchical`` with numba
typed dicts and ``heapq`` on a list of tuples (numba orders tuples like Python);
every run checks that its merges and savings equal the reference's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_NUMBA_PORT = """
import heapq
import numpy as np
from numba import njit, types
from numba.typed import Dict, List


@njit(cache=True)
def merge_loop(area, cost, pairs, shared, n_segments):
    n = len(area)
    area = area.copy()
    cost = cost.copy()
    neighbours = List()
    for _ in range(n):
        neighbours.append(Dict.empty(key_type=types.int64, value_type=types.float64))
    for e in range(len(pairs)):
        i, j, w = pairs[e, 0], pairs[e, 1], shared[e]
        if i == j:
            continue
        neighbours[i][j] = neighbours[i].get(j, 0.0) + w
        neighbours[j][i] = neighbours[j].get(i, 0.0) + w
    version = np.zeros(n, np.int64)
    alive = np.ones(n, np.bool_)
    heap = [(0.0, -1, -1, -1, -1)]
    heap.pop()
    for i in range(n):
        ci, ai = cost[i], area[i]
        for j, w in neighbours[i].items():
            if j > i:
                saving = ci / ai + cost[j] / area[j] - (ci + cost[j] - 2.0 * w) / (ai + area[j])
                heap.append((-saving, i, j, 0, 0))
    if len(heap) > 0:
        heapq.heapify(heap)
    parent = np.arange(n)
    merges = np.empty((max(n - 1, 0), 2), np.int64)
    savings = np.empty(max(n - 1, 0))
    n_merges = 0
    n_clusters = n
    while n_clusters > n_segments and len(heap) > 0:
        neg, i, j, vi, vj = heapq.heappop(heap)
        if not (alive[i] and alive[j]) or version[i] != vi or version[j] != vj:
            continue
        if len(neighbours[i]) < len(neighbours[j]):
            i, j = j, i
        nbr_i, nbr_j = neighbours[i], neighbours[j]
        c_ij = nbr_i.pop(j)
        nbr_j.pop(i)
        for t, w in nbr_j.items():
            nbr_t = neighbours[t]
            nbr_t.pop(j)
            total = nbr_i.get(t, 0.0) + w
            nbr_i[t] = total
            nbr_t[i] = total
        neighbours[j] = Dict.empty(key_type=types.int64, value_type=types.float64)
        alive[j] = False
        cost[i] = cost[i] + cost[j] - 2.0 * c_ij
        area[i] = area[i] + area[j]
        version[i] += 1
        parent[j] = i
        merges[n_merges, 0], merges[n_merges, 1] = i, j
        savings[n_merges] = -neg
        n_merges += 1
        n_clusters -= 1
        ci, ai, vi = cost[i], area[i], version[i]
        for t, w in nbr_i.items():
            saving = ci / ai + cost[t] / area[t] - (ci + cost[t] - 2.0 * w) / (ai + area[t])
            if i < t:
                heapq.heappush(heap, (-saving, i, t, vi, version[t]))
            else:
                heapq.heappush(heap, (-saving, t, i, version[t], vi))
    return parent, merges[:n_merges], savings[:n_merges]
"""


def _graph(root: Path, model_id: int):
    from segxfer.dual_graph import build_dual_graph
    from segxfer.hierarchical import initial_cut_costs
    from segxfer.io import load_mesh

    mesh = load_mesh(root / "off" / f"{model_id}.off")
    g = build_dual_graph(mesh.vertices, mesh.faces)
    return g, initial_cut_costs(g.n_faces, g.pairs, g.cost)


def child(root: Path, model_id: int, way: str, port_dir: str, runs: int) -> dict:
    """In this (new) process: import what ``way`` needs, first call, then warm calls."""
    from segxfer import hierarchical

    g, cut = _graph(root, model_id)
    ref = hierarchical.agglomerate(g.face_areas, g.pairs, g.cost, 10, backend="python")
    start = time.perf_counter()
    if way == "numba":
        sys.path.insert(0, port_dir)
        import _numba_port
        import numba  # noqa: F401

        def call():
            return _numba_port.merge_loop(g.face_areas, cut, g.pairs, g.cost, 10)[1:]
    else:
        backend = "compiled" if way == "c" else "python"
        if way == "c":
            import segxfer._agglomerate  # noqa: F401

        def call():
            r = hierarchical.agglomerate(g.face_areas, g.pairs, g.cost, 10, backend=backend)
            return r.merges, r.savings

    import_s = time.perf_counter() - start
    start = time.perf_counter()
    merges, savings = call()
    first_s = time.perf_counter() - start
    same = bool(np.array_equal(merges, ref.merges) and np.array_equal(savings, ref.savings))
    warm = []
    for _ in range(runs):
        start = time.perf_counter()
        call()
        warm.append(time.perf_counter() - start)
    return {"import_s": import_s, "first_s": first_s, "warm": warm, "same": same}


def _run(args: list[str], env: dict) -> dict:
    proc = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=False, env=env
    )
    if proc.returncode != 0:
        raise RuntimeError(f"child {args} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--psb", default=None)
    parser.add_argument("--model", type=int, default=24)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--child", nargs=2, metavar=("WAY", "PORT_DIR"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    from segxfer.datasets.psb import find_psb_root

    root = find_psb_root(args.psb)
    if root is None:
        print("skipped: PSB data not found (set --psb or SEGXFER_PSB_DIR)")
        return 0
    if args.child:
        way, port_dir = args.child
        print(json.dumps(child(root, args.model, way, port_dir, args.runs)))
        return 0
    try:
        import numba
    except ImportError:
        print("skipped: numba is not installed (pip install numba)")
        return 0
    from segxfer.hierarchical import compiled_available

    common = ["--psb", str(root), "--model", str(args.model), "--runs", str(args.runs)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "_numba_port.py").write_text(_NUMBA_PORT)
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "cache"))
        compile_run = _run([*common, "--child", "numba", tmp], env)
        cached = [_run([*common, "--child", "numba", tmp], env) for _ in range(args.runs)]
        rows.append(("numba, empty cache (JIT compile)", [compile_run]))
        rows.append(("numba, cache=True cache loaded", cached))
        if compiled_available():
            rows.append(("C (segxfer._agglomerate)", [_run([*common, "--child", "c", tmp], env)]))
            rows[-1][1].extend(
                _run([*common, "--child", "c", tmp], env) for _ in range(args.runs - 1)
            )
        py = [_run([*common, "--child", "python", tmp], env) for _ in range(args.runs)]
        rows.append(("pure Python (reference)", py))
    print(
        f"date: {time.strftime('%Y-%m-%d %H:%M')}; numba {numba.__version__}, numpy "
        f"{np.__version__}; PSB model {args.model}, 10 clusters; load {os.getloadavg()[0]:.2f}; "
        f"median (min-max) seconds over {args.runs} processes\n"
    )
    print("| loop | import | first call | import + first call | warm call | same merges |")
    print("|---|---|---|---|---|---|")

    def med(values):
        return f"{np.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"

    for name, runs in rows:
        imp = [r["import_s"] for r in runs]
        first = [r["first_s"] for r in runs]
        both = [r["import_s"] + r["first_s"] for r in runs]
        warm = [w for r in runs for w in r["warm"]]
        same = all(r["same"] for r in runs)
        print(f"| {name} | {med(imp)} | {med(first)} | {med(both)} | {med(warm)} | {same} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
