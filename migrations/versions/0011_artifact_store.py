"""artifact store: artifacts kept in the database, chunked, so every host with its URL has them

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-28 12:00:00.000000
"""

from collections.abc import Sequence

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
