"""segments.representative and segment_alignments.via_segment_id: alignment work
that grows linearly.

Issue 15: instead of registering every ordered pair of a cluster's segments
(quadratic), each segment is registered to a few representatives of its cluster and
any other pair's map is composed through one (:mod:`segxfer.representatives`).
``segments.representative`` is a representative's rank in its cluster (0 first),
chosen once when the category is aligned and kept when meshes are added, NULL for
the other segments (and for every segment of a category aligned before this
revision, until its next ``align_category`` job chooses them).
``segment_alignments.via_segment_id`` is the representative a stored composed map
(``path = 'composed'``) went through; NULL for a registration, so rows written
before this revision read as what they were. Rows go with their segments.

Revision ID: 0009
Revises: 0008
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | Sequence[str] | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("segments", sa.Column("representative", sa.Integer(), nullable=True))
    with op.batch_alter_table("segment_alignments") as batch:
        batch.add_column(sa.Column("via_segment_id", sa.Integer(), nullable=True))
        batch.create_foreign_key(
            op.f("fk_segment_alignments_via_segment_id_segments"),
            "segments",
            ["via_segment_id"],
            ["id"],
            ondelete="CASCADE",
        )


def downgrade() -> None:
    with op.batch_alter_table("segment_alignments") as batch:
        batch.drop_constraint(
            op.f("fk_segment_alignments_via_segment_id_segments"), type_="foreignkey"
        )
        batch.drop_column("via_segment_id")
    op.drop_column("segments", "representative")
