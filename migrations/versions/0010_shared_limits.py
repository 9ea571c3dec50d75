"""shared limits: sliding-window counters every web process and host counts in

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-28 12:00:00.000000
"""

from collections.abc import Sequence

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
