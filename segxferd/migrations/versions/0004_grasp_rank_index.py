"""grasps: an index in query order, so "best grasps of a mesh" reads 50 rows, not all.

The API lists a mesh's grasps by ``coalesce(robustness, -1) DESC, id DESC`` (grasps not
evaluated yet last). This expression index serves that order (and the keyset cursor)
directly on SQLite and Postgres; it replaces the plain ``(mesh_id, robustness)`` index.

Revision ID: 0004
Revises: 0003
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

RANK = "coalesce(robustness, -1.0) DESC"


def upgrade() -> None:
    op.drop_index("ix_grasps_mesh_id_robustness", table_name="grasps")
    op.create_index("ix_grasps_mesh_rank", "grasps", ["mesh_id", sa.text(RANK), sa.text("id DESC")])


def downgrade() -> None:
    op.drop_index("ix_grasps_mesh_rank", table_name="grasps")
    op.create_index("ix_grasps_mesh_id_robustness", "grasps", ["mesh_id", "robustness"])
