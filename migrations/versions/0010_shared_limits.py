"""shared limits: sliding-window counters every web process and host counts in

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-28 12:00:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "limit_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("scope", sa.String(length=32), nullable=False),
        sa.Column("key_hash", sa.String(length=64), nullable=False),
        sa.Column("at", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_limit_events")),
    )
    op.create_index(
        "ix_limit_events_scope_key_hash_at",
        "limit_events",
        ["scope", "key_hash", "at"],
        unique=False,
    )


def downgrade() -> None:
    op.drop_index("ix_limit_events_scope_key_hash_at", table_name="limit_events")
    op.drop_table("limit_events")
