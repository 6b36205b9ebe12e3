"""schemathesis over the whole API, longer than the test suite's run, on SQLite and
on Postgres: the counts of cases, statuses and failures per check.

The driver is the suite's (``tests/segxferd/_fuzz.py``): the app in process (ASGI),
a seeded database (a processed two-mug category, sampled propagated grasps, a
label), every operation in positive and negative modes, every check that applies.
Postgres is a new database on ``--pg-url`` (dropped afterwards; skipped with the
reason when unreachable).

    python benchmarks/fuzz_api.py --max-examples 50
"""

from __future__ import annotations

import argparse
import logging
import re
import secrets
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the suite's driver: tests/segxferd/_fuzz.py

from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy.exc import OperationalError  # noqa: E402

from segxferd.api.app import create_app  # noqa: E402
from segxferd.settings import Settings  # noqa: E402
from segxferd.store.db import make_engine  # noqa: E402
from tests.segxferd._fuzz import fuzz, keyed, seed  # noqa: E402

log = logging.getLogger("fuzz_api")
PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def run(backend: str, url: str, data_dir: Path, max_examples: int) -> None:
    settings, token = keyed(Settings(database_url=url, data_dir=data_dir, max_faces=20_000))
    app = create_app(settings)
    start = time.perf_counter()
    auth = {"Authorization": f"Bearer {token}"}
    with TestClient(app, raise_server_exceptions=False, headers=auth) as client:
        seed(client)
        report = fuzz(app, max_examples, token=token)
    seconds = time.perf_counter() - start
    server_errors = sum(1 for title, _ in report.failures if title == "Server error")
    log.info(
        "%s: %d cases over %d operations in %.0f s; %d server-error operations, "
        "%d failures (check × operation)",
        backend,
        report.cases,
        report.operations,
        seconds,
        server_errors,
        len(report.failures),
    )
    log.info("%s: statuses %s", backend, dict(sorted(report.statuses.items())))
    log.info("%s: refusals no schema can state %s", backend, dict(report.excused))
    for (title, op), text in sorted(report.failures.items()):
        status = re.search(r"^\[(\d{3})\]", text, re.M)
        instance = re.search(r'"instance":"([^"]*)"', text)
        detail = re.search(r'"detail":"([^"]{0,160})', text)
        log.info(
            "%s: FAIL %s | %s | %s %s %s",
            backend,
            title,
            op,
            status.group(1) if status else "",
            instance.group(1) if instance else "",
            detail.group(1) if detail else "",
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-examples", type=int, default=50)
    parser.add_argument("--pg-url", default=PG_URL)
    parser.add_argument("--backend", choices=["sqlite", "postgresql", "both"], default="both")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for name in ("segxferd", "httpx", "segxfer"):
        logging.getLogger(name).setLevel(logging.CRITICAL)  # the 500s' tracebacks
    with tempfile.TemporaryDirectory() as tmp:
        if args.backend in ("sqlite", "both"):
            run("sqlite", f"sqlite:///{tmp}/fuzz.db", Path(tmp), args.max_examples)
        if args.backend in ("postgresql", "both"):
            admin = make_engine(
                args.pg_url, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3}
            )
            try:
                with admin.connect():
                    pass
            except OperationalError as exc:
                log.info("postgresql: skipped, not reachable at %s: %s", args.pg_url, exc.orig)
                return 0
            name = f"segxfer_fuzz_{secrets.token_hex(6)}"
            with admin.connect() as conn:
                conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
            try:
                url = admin.url.set(database=name).render_as_string(hide_password=False)
                run("postgresql", url, Path(tmp), args.max_examples)
            finally:
                with admin.connect() as conn:
                    conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
                admin.dispose()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
