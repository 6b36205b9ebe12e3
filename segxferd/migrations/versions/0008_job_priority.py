"""jobs.priority: interactive work is claimed before bulk work.

Issue 15 ("interactive before bulk"): one grasp added right after an upload waited
163 s in the queue behind the category's ``align_category`` job. Each job now carries
a class, ``priority`` (``segxferd.store.models.JobPriority``: 0 interactive, 10 bulk,
derived from the kind when the job is queued), and a worker claims the lowest
priority first, then the oldest (``ORDER BY priority, created_at, id``); the index
``(status, priority, created_at)`` serves that claim. Rows queued before this
revision get the class of their kind here, so a queue that was waiting when the
service was upgraded is ordered the same way.

Revision ID: 0008
Revises: 0007
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | Sequence[str] | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: The interactive kinds at this revision (segxferd.store.jobs.INTERACTIVE_KINDS then).
_INTERACTIVE = ("sample_grasps", "propagate_grasps")
_BULK = 10


def upgrade() -> None:
    # Plain ADD COLUMN on every backend (SQLite has it, with a constant default).
    op.add_column(
        "jobs",
        sa.Column("priority", sa.Integer(), server_default=str(_BULK), nullable=False),
    )
    jobs = sa.table("jobs", sa.column("kind", sa.String), sa.column("priority", sa.Integer))
    op.execute(jobs.update().where(jobs.c.kind.in_(_INTERACTIVE)).values(priority=0))
    op.create_index(
        op.f("ix_jobs_status_priority_created_at"),
        "jobs",
        ["status", "priority", "created_at"],
        unique=False,
    )


def downgrade() -> None:
    op.drop_index(op.f("ix_jobs_status_priority_created_at"), table_name="jobs")
    # SQLite >= 3.35 drops a column in place.
    op.drop_column("jobs", "priority")
