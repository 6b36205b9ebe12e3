"""A category's page against the size of the jobs table.

``GET /v1/categories/{id}`` reads the category's counts and stages
(:func:`segxferd.api.convert.category_state_out`), and ``GET /v1/categories`` does that
for each category of its page. Both look up the category's jobs. The script fills a
scratch store with ``--categories`` categories and ``--jobs`` finished jobs spread over
them (as ``insert_job`` writes them, one bulk insert), then times
``category_state_out`` for the oldest, a middle and the newest category and for the
first page of 50, in-process (no HTTP),
``--repeat`` times each, and prints the median and the largest.

    python benchmarks/category_page.py --backend sqlite --jobs 100000
    python benchmarks/category_page.py --backend postgresql --jobs 100000

It runs on any revision of the store (it only inserts rows and reads pages), so the
same command measures the code before and after a change.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import create_engine, insert, text

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from segxferd.api.convert import category_state_out
from segxferd.store.db import make_engine, make_sessionmaker, upgrade
from segxferd.store.models import Category, Job, JobStatus, utcnow
from segxferd.store.queries import job_rows

PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
KINDS = ("segment_category", "align_category", "sample_grasps", "propagate_grasps")


def scratch_url(backend: str, name: str, tmp: Path) -> str:
    """A new, empty database: a SQLite file in ``tmp`` or a fresh Postgres database."""
    if backend == "sqlite":
        return f"sqlite:///{tmp / (name + '.db')}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return PG_URL.rsplit("/", 1)[0] + "/" + name


def drop(backend: str, name: str) -> None:
    if backend == "postgresql":
        admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def fill(engine, n_categories: int, n_jobs: int) -> None:
    """``n_categories`` ready categories and ``n_jobs`` succeeded jobs: each
    category's jobs one after another (it was processed and used, then the next
    came), the kinds round robin within it."""
    has_column = hasattr(Job, "category_id")
    now = utcnow()
    with engine.begin() as conn:
        conn.execute(
            insert(Category),
            [{"name": f"c{i}", "params": {}, "status": "ready"} for i in range(n_categories)],
        )
        ids = [r[0] for r in conn.execute(text("SELECT id FROM categories ORDER BY id"))]
        rows = []
        per_category = -(-n_jobs // len(ids))
        for j in range(n_jobs):
            category = ids[j // per_category]
            row = {
                "kind": KINDS[j % len(KINDS)],
                "payload": {"category_id": category},
                "status": JobStatus.SUCCEEDED,
                "created_at": now,
                "updated_at": now,
                "run_after": now,
            }
            if has_column:
                row["category_id"] = category
            rows.append(row)
        for start in range(0, len(rows), 10_000):
            conn.execute(insert(Job), rows[start : start + 10_000])


def timed(fn, repeat: int) -> tuple[float, float]:
    fn()  # warm
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, max(times) * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--backend", choices=("sqlite", "postgresql"), default="sqlite")
    parser.add_argument("--categories", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args(argv)

    name = f"segxfer_category_page_{os.getpid()}"
    with tempfile.TemporaryDirectory() as tmp:
        url = scratch_url(args.backend, name, Path(tmp))
        try:
            engine = make_engine(url)
            upgrade(engine)
            fill(engine, args.categories, args.jobs)
            if args.backend == "postgresql":
                with engine.connect() as conn:
                    conn.execute(text("ANALYZE"))
                    conn.commit()
            factory = make_sessionmaker(engine)
            with factory() as session:
                categories = session.query(Category).order_by(Category.id).all()

                def one(category: Category) -> Callable[[], None]:
                    return lambda: category_state_out(session, category)

                def page() -> None:
                    for c in categories[:50]:
                        category_state_out(session, c)

                ones = {
                    which: timed(one(categories[i]), args.repeat)
                    for which, i in (
                        ("oldest", 0),
                        ("middle", len(categories) // 2),
                        ("newest", -1),
                    )
                }
                page_ms = timed(page, max(1, args.repeat // 5))
                jobs_ms = timed(
                    lambda: job_rows(session, limit=50, category_id=categories[0].id), args.repeat
                )
            engine.dispose()
        finally:
            drop(args.backend, name)
    print(
        f"{args.backend}, {args.jobs:,} jobs over {args.categories} categories, "
        f"{platform.node()}, load {os.getloadavg()[0]:.2f}"
    )
    print("| read | median ms | max ms |\n|---|---|---|")
    for which, (median, worst) in ones.items():
        print(f"| the {which} category (GET /v1/categories/{{id}}) | {median:.2f} | {worst:.2f} |")
    print(f"| the first page of 50 (GET /v1/categories) | {page_ms[0]:.1f} | {page_ms[1]:.1f} |")
    print(
        "| the oldest category's 50 newest jobs (GET /v1/jobs?category_id=) | "
        f"{jobs_ms[0]:.2f} | {jobs_ms[1]:.2f} |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
