"""Indexes for blob reference checks on eviction and for a log's frame indices (ingestion resume).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index("ix_samples_blob_key", "samples", ["blob_key"], unique=False)
    op.create_index("ix_samples_log_frame", "samples", ["log_id", "frame_index"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_samples_log_frame", table_name="samples")
    op.drop_index("ix_samples_blob_key", table_name="samples")
