"""shared limits: sliding-window counters every web process and host counts in, and the
places of participants' games by client address (the per-address game caps)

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
    op.create_table(
        "game_places",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("server_instance", sa.String(length=64), nullable=False),
        sa.Column("address_hash", sa.String(length=64), nullable=False),
        sa.Column("paused_at", sa.Float(), nullable=True),
        sa.ForeignKeyConstraint(
            ["server_instance"],
            ["server_instances.id"],
            name=op.f("fk_game_places_server_instance_server_instances"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_game_places")),
    )
    op.create_index(
        op.f("ix_game_places_address_hash"), "game_places", ["address_hash"], unique=False
    )
    op.create_index(
        op.f("ix_game_places_server_instance"), "game_places", ["server_instance"], unique=False
    )


def downgrade() -> None:
    op.drop_index(op.f("ix_game_places_server_instance"), table_name="game_places")
    op.drop_index(op.f("ix_game_places_address_hash"), table_name="game_places")
    op.drop_table("game_places")
    op.drop_index("ix_limit_events_scope_key_hash_at", table_name="limit_events")
    op.drop_table("limit_events")
