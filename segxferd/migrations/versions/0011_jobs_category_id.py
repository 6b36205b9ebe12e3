"""jobs.category_id: a category's jobs found by an index, not by the JSON payload.

Issue 15: ``GET /v1/categories/{id}`` (its ``stages`` and ``active_jobs``), the job
list's ``category_id`` filter and the segmentation's "is a job pending" check each
filtered the jobs table on ``payload->>'category_id'``, which no index serves: every
category read scanned every job row, and the table keeps every job ever run. The
category a job belongs to is now a column of its own, set when the job is queued
(from the payload's ``category_id``, NULL for a job of no category), with three
indexes: ``(category_id, id)`` for a category's jobs newest first (the job list),
``(category_id, kind, id)`` for its newest job of a kind (the stages) and
``(category_id, status)`` for its active ones. It is not a foreign key: a job's row
outlives a deleted category, as the payload did. Rows queued before this revision get it from their payload here.

Revision ID: 0011
Revises: 0010
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision: str = "0011"
down_revision: str | Sequence[str] | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("jobs", sa.Column("category_id", sa.Integer(), nullable=True))
    jobs = sa.table(
        "jobs",
        sa.column("id", sa.Integer),
        sa.column("payload", sa.JSON().with_variant(JSONB(), "postgresql")),
        sa.column("category_id", sa.Integer),
    )
    _backfill(op.get_bind(), jobs)
    op.create_index(op.f("ix_jobs_category_id_id"), "jobs", ["category_id", "id"])
    op.create_index(op.f("ix_jobs_category_id_kind_id"), "jobs", ["category_id", "kind", "id"])
    op.create_index(op.f("ix_jobs_category_id_status"), "jobs", ["category_id", "status"])


def _backfill(conn: sa.Connection, jobs: sa.TableClause) -> None:
    """Copy each row's integer ``payload.category_id`` into the column, read in Python:
    a stored payload is not validated (``insert_job`` takes any JSON), and a SQL cast
    of a string there would fail the whole migration on Postgres."""
    by_category: dict[int, list[int]] = {}
    for job_id, payload in conn.execute(sa.select(jobs.c.id, jobs.c.payload)):
        value = payload.get("category_id") if isinstance(payload, dict) else None
        if isinstance(value, int) and not isinstance(value, bool):
            by_category.setdefault(value, []).append(job_id)
    for category_id, job_ids in by_category.items():
        for start in range(0, len(job_ids), 500):
            conn.execute(
                jobs.update()
                .where(jobs.c.id.in_(job_ids[start : start + 500]))
                .values(category_id=category_id)
            )


def downgrade() -> None:
    op.drop_index(op.f("ix_jobs_category_id_status"), table_name="jobs")
    op.drop_index(op.f("ix_jobs_category_id_kind_id"), table_name="jobs")
    op.drop_index(op.f("ix_jobs_category_id_id"), table_name="jobs")
    # SQLite >= 3.35 drops a column in place.
    op.drop_column("jobs", "category_id")
