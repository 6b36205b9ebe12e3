"""How long the synthetic categories take to generate (segxfer.datasets.synthetic).

Every test of the segmentation, clustering and transfer builds synthetic meshes,
so their cost is the test suite's cost. Target: a mesh of the default 3,000
faces in under 2 s (typically about 0.1 s) on one core, whatever manifold3d
major is installed (with 4.0 and the union of before, a table took 7 s because
4.0 merged each flat side into a few long triangles that the clean-up then had
to repair).

    python benchmarks/synthetic.py                  # 20 meshes of each kind, seed 0
    python benchmarks/synthetic.py --meshes 50 --seed 3

Prints Markdown (paste it into BENCHMARKS.md) with the manifold3d version.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from datetime import date
from importlib.metadata import version

import numpy as np

from segxfer.datasets.synthetic import CATEGORIES, make_mesh

TARGET_SECONDS = 2.0


def time_kind(kind: str, n: int, seed: int) -> dict[str, float]:
    """Seconds and faces of ``n`` meshes of one kind, seeded like make_category."""
    seconds, faces = [], []
    for i in range(n):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i,)))
        start = time.perf_counter()
        mesh = make_mesh(kind, rng)
        seconds.append(time.perf_counter() - start)
        faces.append(len(mesh.faces))
    return {
        "median": statistics.median(seconds),
        "max": max(seconds),
        "total": sum(seconds),
        "faces": statistics.median(faces),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", type=int, default=20, help="meshes per kind")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(
        f"{date.today()}, {platform.node()} ({platform.processor() or platform.machine()}), "
        f"Python {platform.python_version()}, manifold3d {version('manifold3d')}, "
        f"numpy {version('numpy')}; `python benchmarks/synthetic.py --meshes {args.meshes} "
        f"--seed {args.seed}`\n"
    )
    print("| kind | meshes | median faces | median s | max s | total s | max ≤ 2 s |")
    print("|---|---|---|---|---|---|---|")
    for kind in CATEGORIES:
        row = time_kind(kind, args.meshes, args.seed)
        ok = "yes" if row["max"] <= TARGET_SECONDS else "**no**"
        print(
            f"| {kind} | {args.meshes} | {row['faces']:.0f} | {row['median']:.3f} | "
            f"{row['max']:.3f} | {row['total']:.2f} | {ok} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
