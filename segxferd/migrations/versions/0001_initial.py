"""Initial schema: every table of ``segxferd.store.models``.

Revision ID: 0001
Revises:
Create Date: 2026-12-15 00:16:15.750742
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: JSON, stored as JSONB on Postgres (as in the models).
JSONType = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "categories",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("params", JSONType, nullable=False),
        sa.Column(
            "status",
            sa.Enum(
                "pending",
                "processing",
                "ready",
                "failed",
                name="category_status",
                native_enum=False,
                create_constraint=True,
                length=16,
            ),
            server_default="pending",
            nullable=False,
        ),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.Column(
            "updated_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_categories")),
        sa.UniqueConstraint("name", name=op.f("uq_categories_name")),
    )
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=64), nullable=False),
        sa.Column(
            "status",
            sa.Enum(
                "queued",
                "running",
                "succeeded",
                "failed",
                "cancelled",
                name="job_status",
                native_enum=False,
                create_constraint=True,
                length=16,
            ),
            server_default="queued",
            nullable=False,
        ),
        sa.Column("payload", JSONType, nullable=False),
        sa.Column("result", JSONType, nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("attempts", sa.Integer(), server_default="0", nullable=False),
        sa.Column("max_attempts", sa.Integer(), server_default="3", nullable=False),
        sa.Column("lease_owner", sa.String(length=128), nullable=True),
        sa.Column("lease_expires_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column(
            "run_after", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.Column("progress", sa.Float(), server_default="0", nullable=False),
        sa.Column("progress_message", sa.Text(), nullable=True),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.Column(
            "updated_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.CheckConstraint(
            "attempts >= 0 AND max_attempts >= 1", name=op.f("ck_jobs_attempts_range")
        ),
        sa.CheckConstraint("progress >= 0 AND progress <= 1", name=op.f("ck_jobs_progress_range")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_jobs")),
    )
    op.create_index(op.f("ix_jobs_status_run_after"), "jobs", ["status", "run_after"], unique=False)

    op.create_table(
        "cluster_models",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("category_id", sa.Integer(), nullable=False),
        sa.Column("n_components", sa.Integer(), nullable=False),
        sa.Column("arrays", sa.LargeBinary(), nullable=False),
        sa.Column("params", JSONType, nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["category_id"],
            ["categories.id"],
            name=op.f("fk_cluster_models_category_id_categories"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_cluster_models")),
        sa.UniqueConstraint("category_id", name=op.f("uq_cluster_models_category_id")),
    )
    op.create_table(
        "clusters",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("category_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["category_id"],
            ["categories.id"],
            name=op.f("fk_clusters_category_id_categories"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_clusters")),
        sa.UniqueConstraint("category_id", "index", name=op.f("uq_clusters_category_id_index")),
    )
    op.create_table(
        "meshes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("category_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=255), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("format", sa.String(length=16), nullable=False),
        sa.Column("n_vertices", sa.Integer(), nullable=False),
        sa.Column("n_faces", sa.Integer(), nullable=False),
        sa.Column("bbox_min", sa.LargeBinary(), nullable=False),
        sa.Column("bbox_max", sa.LargeBinary(), nullable=False),
        sa.Column("scale", sa.Float(), nullable=False),
        sa.Column("units", sa.String(length=16), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.Column("vertices", sa.LargeBinary(), nullable=False),
        sa.Column("faces", sa.LargeBinary(), nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["category_id"],
            ["categories.id"],
            name=op.f("fk_meshes_category_id_categories"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_meshes")),
        sa.UniqueConstraint("category_id", "sha256", name=op.f("uq_meshes_category_id_sha256")),
    )
    op.create_table(
        "segmentations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("mesh_id", sa.Integer(), nullable=False),
        sa.Column("labels", sa.LargeBinary(), nullable=False),
        sa.Column("params", JSONType, nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["mesh_id"],
            ["meshes.id"],
            name=op.f("fk_segmentations_mesh_id_meshes"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_segmentations")),
        sa.UniqueConstraint("mesh_id", name=op.f("uq_segmentations_mesh_id")),
    )
    op.create_table(
        "segments",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("segmentation_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("area", sa.Float(), nullable=False),
        sa.Column("perimeter", sa.Float(), nullable=False),
        sa.Column("cut_cost", sa.Float(), nullable=False),
        sa.Column("eigenvalues", sa.LargeBinary(), nullable=False),
        sa.Column("descriptor", sa.LargeBinary(), nullable=False),
        sa.Column("cluster_id", sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(
            ["cluster_id"],
            ["clusters.id"],
            name=op.f("fk_segments_cluster_id_clusters"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["segmentation_id"],
            ["segmentations.id"],
            name=op.f("fk_segments_segmentation_id_segmentations"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_segments")),
        sa.UniqueConstraint(
            "segmentation_id", "index", name=op.f("uq_segments_segmentation_id_index")
        ),
    )
    op.create_index(op.f("ix_segments_cluster_id"), "segments", ["cluster_id"], unique=False)

    op.create_table(
        "grasps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("mesh_id", sa.Integer(), nullable=False),
        sa.Column("segment_id", sa.Integer(), nullable=True),
        sa.Column(
            "kind",
            sa.Enum(
                "human",
                "sampled",
                "imported",
                "transferred",
                name="grasp_kind",
                native_enum=False,
                create_constraint=True,
                length=16,
            ),
            nullable=False,
        ),
        sa.Column("parent_id", sa.Integer(), nullable=True),
        sa.Column("root_id", sa.Integer(), nullable=True),
        sa.Column("c1_face", sa.Integer(), nullable=False),
        sa.Column("c2_face", sa.Integer(), nullable=False),
        sa.Column("barycentrics", sa.LargeBinary(), nullable=False),
        sa.Column("center", sa.LargeBinary(), nullable=False),
        sa.Column("axis", sa.LargeBinary(), nullable=False),
        sa.Column("width", sa.Float(), nullable=False),
        sa.Column("robustness", sa.Float(), nullable=True),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.CheckConstraint(
            "kind <> 'transferred' OR (parent_id IS NOT NULL AND root_id IS NOT NULL)",
            name=op.f("ck_grasps_transferred_has_lineage"),
        ),
        sa.ForeignKeyConstraint(
            ["mesh_id"], ["meshes.id"], name=op.f("fk_grasps_mesh_id_meshes"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["parent_id"],
            ["grasps.id"],
            name=op.f("fk_grasps_parent_id_grasps"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["root_id"], ["grasps.id"], name=op.f("fk_grasps_root_id_grasps"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["segment_id"],
            ["segments.id"],
            name=op.f("fk_grasps_segment_id_segments"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_grasps")),
    )
    op.create_index(
        op.f("ix_grasps_mesh_id_robustness"), "grasps", ["mesh_id", "robustness"], unique=False
    )
    op.create_index(op.f("ix_grasps_parent_id"), "grasps", ["parent_id"], unique=False)
    op.create_index(op.f("ix_grasps_root_id"), "grasps", ["root_id"], unique=False)
    op.create_index(op.f("ix_grasps_segment_id"), "grasps", ["segment_id"], unique=False)

    op.create_table(
        "labels",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column(
            "target",
            sa.Enum(
                "grasp",
                "cluster",
                name="label_target",
                native_enum=False,
                create_constraint=True,
                length=16,
            ),
            nullable=False,
        ),
        sa.Column("grasp_id", sa.Integer(), nullable=True),
        sa.Column("cluster_id", sa.Integer(), nullable=True),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column(
            "kind",
            sa.Enum(
                "task",
                "affordance",
                name="label_kind",
                native_enum=False,
                create_constraint=True,
                length=16,
            ),
            nullable=False,
        ),
        sa.Column("origin_label_id", sa.Integer(), nullable=True),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.CheckConstraint(
            "(target = 'grasp' AND grasp_id IS NOT NULL AND cluster_id IS NULL) OR (target = 'cluster' AND cluster_id IS NOT NULL AND grasp_id IS NULL)",
            name=op.f("ck_labels_one_target"),
        ),
        sa.ForeignKeyConstraint(
            ["cluster_id"],
            ["clusters.id"],
            name=op.f("fk_labels_cluster_id_clusters"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["grasp_id"], ["grasps.id"], name=op.f("fk_labels_grasp_id_grasps"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["origin_label_id"],
            ["labels.id"],
            name=op.f("fk_labels_origin_label_id_labels"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_labels")),
        sa.UniqueConstraint("cluster_id", "name", name=op.f("uq_labels_cluster_id_name")),
        sa.UniqueConstraint(
            "grasp_id",
            "name",
            "origin_label_id",
            name=op.f("uq_labels_grasp_id_name_origin_label_id"),
        ),
    )
    op.create_index(op.f("ix_labels_name_kind"), "labels", ["name", "kind"], unique=False)
    op.create_index(op.f("ix_labels_origin_label_id"), "labels", ["origin_label_id"], unique=False)
    op.create_index(
        "uq_labels_grasp_id_name_direct",
        "labels",
        ["grasp_id", "name"],
        unique=True,
        sqlite_where=sa.text("origin_label_id IS NULL"),
        postgresql_where=sa.text("origin_label_id IS NULL"),
    )

    op.create_table(
        "transfers",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("source_grasp_id", sa.Integer(), nullable=False),
        sa.Column("result_grasp_id", sa.Integer(), nullable=True),
        sa.Column("target_mesh_id", sa.Integer(), nullable=False),
        sa.Column("source_segment_id", sa.Integer(), nullable=True),
        sa.Column("target_segment_id", sa.Integer(), nullable=True),
        sa.Column("method", sa.String(length=16), nullable=False),
        sa.Column("contacts", sa.String(length=16), nullable=False),
        sa.Column("transform", sa.LargeBinary(), nullable=True),
        sa.Column("lcp", sa.Float(), nullable=True),
        sa.Column("rms", sa.Float(), nullable=True),
        sa.Column("path", sa.String(length=16), nullable=False),
        sa.Column("reason", sa.String(length=32), nullable=True),
        sa.Column("repaired", sa.Boolean(), server_default=sa.false(), nullable=False),
        sa.Column("seconds", sa.Float(), nullable=True),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.CheckConstraint(
            "reason IS NOT NULL OR result_grasp_id IS NOT NULL",
            name=op.f("ck_transfers_success_has_result"),
        ),
        sa.ForeignKeyConstraint(
            ["result_grasp_id"],
            ["grasps.id"],
            name=op.f("fk_transfers_result_grasp_id_grasps"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["source_grasp_id"],
            ["grasps.id"],
            name=op.f("fk_transfers_source_grasp_id_grasps"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["source_segment_id"],
            ["segments.id"],
            name=op.f("fk_transfers_source_segment_id_segments"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["target_mesh_id"],
            ["meshes.id"],
            name=op.f("fk_transfers_target_mesh_id_meshes"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["target_segment_id"],
            ["segments.id"],
            name=op.f("fk_transfers_target_segment_id_segments"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_transfers")),
        sa.UniqueConstraint("result_grasp_id", name=op.f("uq_transfers_result_grasp_id")),
        sa.UniqueConstraint(
            "source_grasp_id",
            "target_mesh_id",
            "target_segment_id",
            "method",
            name="uq_transfers_source_target_method",
        ),
    )
    op.create_index(
        op.f("ix_transfers_source_segment_id"), "transfers", ["source_segment_id"], unique=False
    )
    op.create_index(
        op.f("ix_transfers_target_mesh_id"), "transfers", ["target_mesh_id"], unique=False
    )
    op.create_index(
        op.f("ix_transfers_target_segment_id"), "transfers", ["target_segment_id"], unique=False
    )
    op.create_index(
        "uq_transfers_source_mesh_method_nullseg",
        "transfers",
        ["source_grasp_id", "target_mesh_id", "method"],
        unique=True,
        sqlite_where=sa.text("target_segment_id IS NULL"),
        postgresql_where=sa.text("target_segment_id IS NULL"),
    )


def downgrade() -> None:
    op.drop_table("transfers")
    op.drop_table("labels")
    op.drop_table("grasps")
    op.drop_table("segments")
    op.drop_table("segmentations")
    op.drop_table("meshes")
    op.drop_table("clusters")
    op.drop_table("cluster_models")
    op.drop_table("jobs")
    op.drop_table("categories")
