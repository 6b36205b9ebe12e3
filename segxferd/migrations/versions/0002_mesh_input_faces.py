"""meshes: the input face of every stored triangle, so labels map back to the file.

``segxfer.mesh.load_mesh`` drops degenerate faces and splits polygons; a
per-face result on the stored (cleaned) faces reaches the file's own face order
through ``input_face_index`` ``(n_faces,) int64`` and ``n_input_faces``. Rows
stored before this revision get NULL (their files can be re-parsed).

Revision ID: 0002
Revises: 0001
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("meshes") as batch:
        batch.add_column(sa.Column("n_input_faces", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("input_face_index", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("meshes") as batch:
        batch.drop_column("input_face_index")
        batch.drop_column("n_input_faces")
