"""mesh_alignments: one stored whole-mesh alignment per (source mesh, target mesh) pair.

Issue 15: a propagated grasp's whole-mesh fallback transfers (``params.transfer.fallback``)
registered the source mesh onto every mesh the segment transfer did not serve, again
for every grasp, because only segment pairs were stored (``segment_alignments``,
migration 0005). This table keeps them like the segment pairs: keyed by the two
meshes and ``params_key`` (the alignment parameters, sample count and seed), rows go
with their meshes, so a later grasp of the same mesh registers nothing.

Revision ID: 0010
Revises: 0009
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | Sequence[str] | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "mesh_alignments",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("source_mesh_id", sa.Integer(), nullable=False),
        sa.Column("target_mesh_id", sa.Integer(), nullable=False),
        sa.Column("params_key", sa.String(length=32), nullable=False),
        sa.Column("path", sa.String(length=16), nullable=False),
        sa.Column("lcp", sa.Float(), nullable=True),
        sa.Column("arrays", sa.LargeBinary(), nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["source_mesh_id"],
            ["meshes.id"],
            name=op.f("fk_mesh_alignments_source_mesh_id_meshes"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["target_mesh_id"],
            ["meshes.id"],
            name=op.f("fk_mesh_alignments_target_mesh_id_meshes"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_mesh_alignments")),
        sa.UniqueConstraint(
            "source_mesh_id",
            "target_mesh_id",
            "params_key",
            name=op.f("uq_mesh_alignments_source_mesh_id_target_mesh_id_params_key"),
        ),
    )
    op.create_index(
        op.f("ix_mesh_alignments_target_mesh_id"), "mesh_alignments", ["target_mesh_id"]
    )


def downgrade() -> None:
    op.drop_index(op.f("ix_mesh_alignments_target_mesh_id"), table_name="mesh_alignments")
    op.drop_table("mesh_alignments")
