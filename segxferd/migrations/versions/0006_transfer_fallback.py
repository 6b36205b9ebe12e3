"""transfers.fallback: which fallback served a mesh; grasps.confidence of transferred grasps.

Issue 11 ("no target left behind"): a propagation transfers each original grasp to the
segments of its cluster and, onto every other mesh that got no working grasp that way,
falls back to the whole-mesh transfer (``method="full"``). The column records that in
the transfer's provenance (``"full"`` or ``"nearest"``); NULL for the paper's segment
method, so rows written before this revision read as what they were.

``grasps.confidence``: for a transferred grasp, the predicted probability that it
works when re-checked (:mod:`segxfer.confidence`), so queries can filter on it; NULL
for originals and for grasps transferred before this revision.

Revision ID: 0006
Revises: 0005
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Plain ADD COLUMN on every backend (SQLite has it): a batch "move and copy" of
    # grasps would drop its expression index ix_grasps_mesh_rank (0004), which
    # SQLAlchemy cannot reflect.
    op.add_column("transfers", sa.Column("fallback", sa.String(length=16), nullable=True))
    op.add_column("grasps", sa.Column("confidence", sa.Float(), nullable=True))


def downgrade() -> None:
    # SQLite >= 3.35 drops a column in place (no copy, so the index stays).
    op.drop_column("grasps", "confidence")
    op.drop_column("transfers", "fallback")
