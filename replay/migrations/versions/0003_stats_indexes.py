"""Histogram bin columns and covering indexes, so stats() aggregates indexes instead of scanning wide rows.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _bin(column: str) -> str:
    # Tenths, 1.0 in the last bin; CASE rather than floor() (not on every SQLite build) or a cast (rounds on PG).
    cases = " ".join(f"WHEN {column} < {(b + 1) / 10} THEN {b}" for b in range(9))
    return f"CASE {cases} ELSE 9 END"


def upgrade() -> None:
    op.add_column("samples", sa.Column("observed_past_bin", sa.SmallInteger(), nullable=False, server_default="0"))
    op.add_column("samples", sa.Column("observed_full_bin", sa.SmallInteger(), nullable=False, server_default="0"))
    op.execute(f"UPDATE samples SET observed_past_bin = {_bin('observed_past')}, "
               f"observed_full_bin = {_bin('observed_full')}")
    op.create_index("ix_samples_log_stats", "samples", ["log_id", "blob_bytes", "x_star_bytes"], unique=False)
    op.create_index(
        "ix_samples_observed_bins", "samples", ["observed_past_bin", "observed_full_bin"], unique=False
    )
    op.create_index("ix_samples_times_sampled", "samples", ["times_sampled"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_samples_times_sampled", table_name="samples")
    op.drop_index("ix_samples_observed_bins", table_name="samples")
    op.drop_index("ix_samples_log_stats", table_name="samples")
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("observed_full_bin")
        batch.drop_column("observed_past_bin")
