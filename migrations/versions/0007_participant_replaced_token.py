"""participants.replaced_token_hash: the token a resume on another device ended, so that the
first device is told `resumed_elsewhere` rather than a bare `no_assignment`

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24 12:00:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("replaced_token_hash", sa.String(length=64), nullable=True))
        batch_op.create_index(
            batch_op.f("ix_participants_replaced_token_hash"), ["replaced_token_hash"]
        )


def downgrade() -> None:
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_participants_replaced_token_hash"))
        batch_op.drop_column("replaced_token_hash")
