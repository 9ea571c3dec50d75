"""study plan: the sample-size plan an experimenter saw before opening, kept with the study

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-28 12:00:00.000000
"""

from collections.abc import Sequence

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
