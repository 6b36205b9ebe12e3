"""transfers.fallback: which fallback served a mesh the grasp's cluster did not reach.

Issue 11 ("no target left behind"): a propagation transfers each original grasp to the
segments of its cluster and, onto every other mesh that got no working grasp that way,
falls back to the whole-mesh transfer (``method="full"``). The column records that in
the transfer's provenance (``"full"``); NULL for the paper's segment method, so rows
written before this revision read as what they were.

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
    with op.batch_alter_table("transfers") as batch:
        batch.add_column(sa.Column("fallback", sa.String(length=16), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("transfers") as batch:
        batch.drop_column("fallback")
