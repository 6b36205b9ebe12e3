"""segment_alignments: one stored alignment per (source segment, target segment) pair.

The design rule "one alignment per (source segment, target segment) pair, cached and
reused for every grasp on it" (docs/ARCHITECTURE.md, data flow step 3). The ``align_category`` job fills it for every pair of segments
in one cluster once a category is segmented, and propagation adds the pairs it
computes, so a new grasp is transferred without registering anything. ``params_key``
names the alignment parameters, sample count and seed the row was computed with (a
change of any of them is a cache miss); rows go with their segments.

Revision ID: 0005
Revises: 0004
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "segment_alignments",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("source_segment_id", sa.Integer(), nullable=False),
        sa.Column("target_segment_id", sa.Integer(), nullable=False),
        sa.Column("params_key", sa.String(length=32), nullable=False),
        sa.Column("path", sa.String(length=16), nullable=False),
        sa.Column("lcp", sa.Float(), nullable=True),
        sa.Column("arrays", sa.LargeBinary(), nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["source_segment_id"],
            ["segments.id"],
            name=op.f("fk_segment_alignments_source_segment_id_segments"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["target_segment_id"],
            ["segments.id"],
            name=op.f("fk_segment_alignments_target_segment_id_segments"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_segment_alignments")),
        sa.UniqueConstraint(
            "source_segment_id",
            "target_segment_id",
            "params_key",
            name=op.f("uq_segment_alignments_source_segment_id_target_segment_id_params_key"),
        ),
    )
    op.create_index(
        op.f("ix_segment_alignments_target_segment_id"),
        "segment_alignments",
        ["target_segment_id"],
    )


def downgrade() -> None:
    op.drop_index(op.f("ix_segment_alignments_target_segment_id"), table_name="segment_alignments")
    op.drop_table("segment_alignments")
