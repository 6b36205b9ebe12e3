"""One propagation of a kept ``benchmarks/scale.py`` database, alone in this process:
its time, peak memory and every row it writes (to compare two versions of the code).

The kept database (``scale.py --keep --db NAME``) is copied (``CREATE DATABASE …
TEMPLATE``) and reset to before its propagation: transfers, transferred grasps and
their labels, mesh alignments and composed/flip segment alignments deleted, the
source grasp's robustness and segment cleared. Then
:func:`segxferd.workers.propagate.propagate` runs on the category's first original
grasp with the environment's settings (``SEGXFER_N_JOBS``), while a thread samples
this process's (and any fan-out's) RSS and PSS every 0.1 s. Prints one JSON line;
``--out`` writes every transfer row (meshes, segments, method, fallback, reason, lcp,
rms, path, repaired, transform, the result grasp's faces, barycentrics, robustness,
confidence, segment) in id order and every stored alignment (pair, path, via, a hash
of its arrays without the timing), to diff against another run::

    PYTHONPATH=/path/to/base python benchmarks/propagate_memory.py --template mem_keep1000 --out base.json
    PYTHONPATH=. python benchmarks/propagate_memory.py --template mem_keep1000 --out new.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import resource
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))  # after PYTHONPATH: the code under test comes from there

import numpy as np  # noqa: E402
import psutil  # noqa: E402
from sqlalchemy import make_url, select, text  # noqa: E402
from sqlalchemy.orm import Session  # noqa: E402

from benchmarks.load import PG_URL  # noqa: E402

RESET = [
    "DELETE FROM labels WHERE grasp_id IN (SELECT id FROM grasps WHERE kind = 'transferred')",
    "DELETE FROM transfers",
    "DELETE FROM grasps WHERE kind = 'transferred'",
    "DELETE FROM mesh_alignments",
    "DELETE FROM segment_alignments WHERE path IN ('composed', 'flip')",
]


def _digest(value) -> str | object:
    if isinstance(value, (bytes, memoryview)):
        return hashlib.sha256(bytes(value)).hexdigest()
    return value


def dump(engine, out: Path) -> None:
    from segxferd.store.models import SegmentAlignment

    with engine.connect() as conn:
        transfers = conn.execute(
            text(
                "SELECT t.target_mesh_id, t.source_segment_id, t.target_segment_id, t.method, "
                "t.fallback, t.reason, t.lcp, t.rms, t.path, t.repaired, t.transform, "
                "g.c1_face, g.c2_face, g.barycentrics, g.robustness, g.confidence, g.segment_id "
                "FROM transfers t LEFT JOIN grasps g ON g.id = t.result_grasp_id ORDER BY t.id"
            )
        ).all()
    alignments = []
    with Session(engine) as session:
        query = select(SegmentAlignment).order_by(
            SegmentAlignment.source_segment_id, SegmentAlignment.target_segment_id
        )
        for row in session.scalars(query):
            h = hashlib.sha256()
            for key, value in sorted(dict(row.arrays).items()):
                v = np.asarray(value)
                h.update(key.encode() + (v[:3] if key == "scores" else v).tobytes())
            pair = (row.source_segment_id, row.target_segment_id)
            alignments.append([*pair, row.path, row.via_segment_id, h.hexdigest()])
    body = {"transfers": [[_digest(x) for x in r] for r in transfers], "alignments": alignments}
    out.write_text(json.dumps(body, default=str))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--template", required=True, help="the kept scale.py database")
    parser.add_argument("--db", default="propagate_memory", help="the copy (dropped first)")
    parser.add_argument("--pg-url", default=PG_URL)
    parser.add_argument("--out", type=Path, default=None, help="write the rows here")
    args = parser.parse_args(argv)
    from segxferd.settings import Settings
    from segxferd.store.db import make_engine, make_sessionmaker
    from segxferd.workers.propagate import propagate

    admin = make_engine(args.pg_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{args.db}" WITH (FORCE)'))
        conn.execute(text(f'CREATE DATABASE "{args.db}" TEMPLATE "{args.template}"'))
    admin.dispose()
    url = make_url(args.pg_url).set(database=args.db).render_as_string(hide_password=False)
    engine = make_engine(url)
    with engine.begin() as conn:
        grasp = conn.execute(
            text("SELECT min(id) FROM grasps WHERE kind <> 'transferred'")
        ).scalar_one()
        for statement in RESET:
            conn.execute(text(statement))
        conn.execute(
            text("UPDATE grasps SET robustness = NULL, segment_id = NULL WHERE id = :g"),
            {"g": grasp},
        )
    peak = {"rss_mb": 0.0, "tree_rss_mb": 0.0, "tree_pss_mb": 0.0}
    stop = threading.Event()
    me = psutil.Process()

    def sample() -> None:
        while not stop.wait(0.1):
            infos = []
            for proc in [me, *me.children(recursive=True)]:
                try:
                    infos.append(proc.memory_full_info())
                except psutil.Error:
                    continue
            peak["rss_mb"] = max(peak["rss_mb"], infos[0].rss / 2**20)
            peak["tree_rss_mb"] = max(peak["tree_rss_mb"], sum(i.rss for i in infos) / 2**20)
            peak["tree_pss_mb"] = max(peak["tree_pss_mb"], sum(i.pss for i in infos) / 2**20)

    before = me.memory_info().rss / 2**20
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.perf_counter()
    result = propagate(make_sessionmaker(engine), [grasp], False, Settings())
    seconds = time.perf_counter() - start
    stop.set()
    sampler.join()
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    line = {"seconds": seconds, "rss_before_mb": before, "maxrss_mb": maxrss, **peak}
    print(json.dumps({**line, "result": result}))
    if args.out:
        dump(engine, args.out)
    engine.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(main())
