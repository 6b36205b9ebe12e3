"""Service workflows: job timing, category errors, stored candidates, job-owned grasps.

- ``jobs.started_at`` / ``finished_at``: when the last attempt was claimed and when the
  job ended (succeeded, failed or cancelled); an index on ``(status, created_at)`` for
  listing large queues.
- ``categories.error``: why the last processing failed (status ``failed``).
- ``segmentations.candidates`` (``.npz``: ``d2 (c, 3, b)``, ``eigenvalues (c, 3)``,
  ``concavity (c,)``), ``eta_r`` and ``sigma_d``: the category-level terms of Eq. 7-10,
  kept so a mesh added later is segmented against the category without recomputing it.
- ``grasps.job_id``: the job that created a grasp (sampled grasps), so a re-run of that
  job replaces its own rows instead of adding more.

Revision ID: 0003
Revises: 0002
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("started_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True))
        batch.create_index("ix_jobs_status_created_at", ["status", "created_at"])
    with op.batch_alter_table("categories") as batch:
        batch.add_column(sa.Column("error", sa.Text(), nullable=True))
    with op.batch_alter_table("segmentations") as batch:
        batch.add_column(sa.Column("candidates", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("eta_r", sa.Float(), nullable=True))
        batch.add_column(sa.Column("sigma_d", sa.Float(), nullable=True))
    with op.batch_alter_table("grasps") as batch:
        batch.add_column(sa.Column("job_id", sa.Integer(), nullable=True))
        batch.create_foreign_key(
            "fk_grasps_job_id_jobs", "jobs", ["job_id"], ["id"], ondelete="SET NULL"
        )
        batch.create_index("ix_grasps_job_id", ["job_id"])


def downgrade() -> None:
    with op.batch_alter_table("grasps") as batch:
        batch.drop_index("ix_grasps_job_id")
        batch.drop_constraint("fk_grasps_job_id_jobs", type_="foreignkey")
        batch.drop_column("job_id")
    with op.batch_alter_table("segmentations") as batch:
        batch.drop_column("sigma_d")
        batch.drop_column("eta_r")
        batch.drop_column("candidates")
    with op.batch_alter_table("categories") as batch:
        batch.drop_column("error")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_index("ix_jobs_status_created_at")
        batch.drop_column("finished_at")
        batch.drop_column("started_at")
