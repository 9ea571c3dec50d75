"""studies: the study protocol's fields (design, practice, completion, texts), source selections
and attention checks, assignment tokens, label positions, paired clips and timings

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20 09:00:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("title", sa.String(200), server_default="", nullable=False))
        batch_op.add_column(
            sa.Column("design", sa.String(16), server_default="single", nullable=False)
        )
        batch_op.add_column(
            sa.Column("practice", sa.Boolean(), server_default=sa.false(), nullable=False)
        )
        batch_op.add_column(sa.Column("target_participants", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("completion_code", sa.String(64), nullable=True))
        batch_op.add_column(sa.Column("completion_url", sa.String(1024), nullable=True))
        batch_op.add_column(sa.Column("consent_text", sa.Text(), server_default="", nullable=False))
        batch_op.add_column(sa.Column("instructions", sa.Text(), server_default="", nullable=False))
        batch_op.add_column(sa.Column("config", sa.JSON(), server_default="{}", nullable=False))
    with op.batch_alter_table("study_sources", schema=None) as batch_op:
        batch_op.add_column(sa.Column("selection", sa.JSON(), server_default="{}", nullable=False))
        batch_op.add_column(sa.Column("attention_answer", sa.String(16), nullable=True))
    with op.batch_alter_table("assignments", schema=None) as batch_op:
        batch_op.add_column(sa.Column("token", sa.String(64), nullable=False))
        batch_op.create_unique_constraint(batch_op.f("uq_assignments_token"), ["token"])
    with op.batch_alter_table("labels", schema=None) as batch_op:
        batch_op.add_column(sa.Column("position", sa.Integer(), server_default="0", nullable=False))
        batch_op.add_column(sa.Column("item", sa.String(64), server_default="", nullable=False))
        batch_op.add_column(sa.Column("clip_right_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("response_ms", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("watched_ms", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_labels_clip_right_id_clips"),
            "clips",
            ["clip_right_id"],
            ["id"],
            ondelete="CASCADE",
        )
        batch_op.drop_constraint(batch_op.f("uq_labels_assignment_id"), type_="unique")
        batch_op.create_unique_constraint(
            "uq_labels_assignment_position", ["assignment_id", "position"]
        )


def downgrade() -> None:
    with op.batch_alter_table("labels", schema=None) as batch_op:
        batch_op.drop_constraint("uq_labels_assignment_position", type_="unique")
        batch_op.create_unique_constraint(
            batch_op.f("uq_labels_assignment_id"), ["assignment_id", "clip_id"]
        )
        batch_op.drop_constraint(batch_op.f("fk_labels_clip_right_id_clips"), type_="foreignkey")
        batch_op.drop_column("watched_ms")
        batch_op.drop_column("response_ms")
        batch_op.drop_column("clip_right_id")
        batch_op.drop_column("item")
        batch_op.drop_column("position")
    with op.batch_alter_table("assignments", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("uq_assignments_token"), type_="unique")
        batch_op.drop_column("token")
    with op.batch_alter_table("study_sources", schema=None) as batch_op:
        batch_op.drop_column("attention_answer")
        batch_op.drop_column("selection")
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.drop_column("config")
        batch_op.drop_column("instructions")
        batch_op.drop_column("consent_text")
        batch_op.drop_column("completion_url")
        batch_op.drop_column("completion_code")
        batch_op.drop_column("target_participants")
        batch_op.drop_column("practice")
        batch_op.drop_column("design")
        batch_op.drop_column("title")
