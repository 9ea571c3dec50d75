"""clips: rendering format (width, height, fps, hud), file digest, the job that made it; study and
source optional (clips of an explicit episode list)

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20 12:00:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("clips", schema=None) as batch_op:
        batch_op.alter_column("study_id", existing_type=sa.Integer(), nullable=True)
        batch_op.alter_column("source_id", existing_type=sa.Integer(), nullable=True)
        batch_op.add_column(sa.Column("width", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("height", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("fps", sa.Integer(), nullable=True))
        batch_op.add_column(
            sa.Column("hud", sa.Boolean(), server_default=sa.false(), nullable=False)
        )
        batch_op.add_column(sa.Column("sha256", sa.String(64), nullable=True))
        batch_op.add_column(sa.Column("job_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_clips_job_id_jobs"), "jobs", ["job_id"], ["id"], ondelete="SET NULL"
        )


def downgrade() -> None:
    op.execute("DELETE FROM clips WHERE study_id IS NULL OR source_id IS NULL")
    with op.batch_alter_table("clips", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_clips_job_id_jobs"), type_="foreignkey")
        batch_op.drop_column("job_id")
        batch_op.drop_column("sha256")
        batch_op.drop_column("hud")
        batch_op.drop_column("fps")
        batch_op.drop_column("height")
        batch_op.drop_column("width")
        batch_op.alter_column("source_id", existing_type=sa.Integer(), nullable=False)
        batch_op.alter_column("study_id", existing_type=sa.Integer(), nullable=False)
