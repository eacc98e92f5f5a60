"""Which learned road labeller labelled a sample (``labels_source`` = "learned"), indexed with the source, so
statistics break the buffer down by label source and a new labeller version finds the samples to re-label.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("samples", sa.Column("labeller_version", sa.String(length=64), nullable=True))
    op.create_index("ix_samples_label_source", "samples", ["labels_source", "labeller_version"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_samples_label_source", table_name="samples")
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("labeller_version")
