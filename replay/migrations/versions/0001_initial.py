"""Initial schema: logs, samples (dense slots), buffer_state, priority_tree, models, jobs.

Revision ID: 0001
Revises:
Create Date: 2026-05-01
"""

from collections.abc import Sequence

from alembic import op
import sqlalchemy as sa


# revision identifiers, used by Alembic.
revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    op.create_table(
        "buffer_state",
        sa.Column("key", sa.String(length=64), nullable=False),
        sa.Column("value", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("key"),
    )
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("payload", sa.JSON(), nullable=False),
        sa.Column("progress", sa.JSON(), nullable=False),
        sa.Column("result", sa.JSON(), nullable=False),
        sa.Column("worker", sa.String(length=128), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("lease_until", sa.DateTime(timezone=True), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_jobs_claim", "jobs", ["status", "kind", "id"], unique=False)

    op.create_table(
        "logs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("original_name", sa.String(length=512), nullable=False),
        sa.Column("path", sa.Text(), nullable=True),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("split", sa.String(length=8), nullable=False),
        sa.Column("world", sa.String(length=32), nullable=True),
        sa.Column("frames", sa.Integer(), nullable=False),
        sa.Column("frames_skipped", sa.Integer(), nullable=False),
        sa.Column("samples", sa.Integer(), nullable=False),
        sa.Column("path_length_m", sa.Float(), nullable=False),
        sa.Column("progress", sa.Float(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("info", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("sha256"),
    )
    op.create_index("ix_logs_split", "logs", ["split"], unique=False)
    op.create_index("ix_logs_status", "logs", ["status"], unique=False)

    op.create_table(
        "models",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("version", sa.String(length=64), nullable=False),
        sa.Column("parent", sa.String(length=64), nullable=True),
        sa.Column("preset", sa.String(length=32), nullable=False),
        sa.Column("path", sa.Text(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("promoted_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("kind", "version", name="uq_models_kind_version"),
    )
    op.create_index("ix_models_kind", "models", ["kind"], unique=False)
    op.create_index("ix_models_status", "models", ["status"], unique=False)

    op.create_table(
        "priority_tree",
        sa.Column("split", sa.String(length=8), nullable=False),
        sa.Column("node", sa.BigInteger(), autoincrement=False, nullable=False),
        sa.Column("total", sa.Double(), nullable=False),
        sa.PrimaryKeyConstraint("split", "node"),
    )
    op.create_table(
        "samples",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("log_id", sa.Integer(), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("slot", sa.BigInteger(), nullable=False),
        sa.Column("log_slot", sa.BigInteger(), nullable=False),
        sa.Column("content_hash", sa.String(length=64), nullable=False),
        sa.Column("frame_index", sa.Integer(), nullable=False),
        sa.Column("timestamp_ns", sa.BigInteger(), nullable=False),
        sa.Column("pose_x", sa.Double(), nullable=False),
        sa.Column("pose_y", sa.Double(), nullable=False),
        sa.Column("pose_yaw", sa.Double(), nullable=False),
        sa.Column("split", sa.String(length=8), nullable=False),
        sa.Column("grid_size", sa.Integer(), nullable=False),
        sa.Column("observed_past", sa.Float(), nullable=False),
        sa.Column("observed_full", sa.Float(), nullable=False),
        sa.Column("labels_source", sa.String(length=16), nullable=False),
        sa.Column("odometry", sa.String(length=16), nullable=False),
        sa.Column("extras", sa.JSON(), nullable=False),
        sa.Column("blob_key", sa.String(length=64), nullable=False),
        sa.Column("blob_bytes", sa.Integer(), nullable=False),
        sa.Column("x_star_key", sa.String(length=64), nullable=True),
        sa.Column("x_star_bytes", sa.Integer(), nullable=False),
        sa.Column("pseudo_gt_version", sa.String(length=64), nullable=True),
        sa.Column("priority", sa.Double(), nullable=False),
        sa.Column("times_sampled", sa.Integer(), nullable=False),
        sa.Column("last_loss", sa.Double(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["log_id"], ["logs.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("content_hash", name="uq_samples_content_hash"),
        sa.UniqueConstraint("log_id", "log_slot", name="uq_samples_log_slot"),
        sa.UniqueConstraint("split", "slot", name="uq_samples_split_slot"),
    )
    op.create_index("ix_samples_pseudo_gt_version", "samples", ["pseudo_gt_version"], unique=False)
    op.create_index("ix_samples_seq", "samples", ["seq"], unique=True)
    op.create_index("ix_samples_split_priority", "samples", ["split", "priority"], unique=False)
    op.create_index("ix_samples_split_seq", "samples", ["split", "seq"], unique=False)
    op.create_index("ix_samples_x_star_key", "samples", ["x_star_key"], unique=False)


def downgrade() -> None:
    """Downgrade schema."""
    op.drop_index("ix_samples_x_star_key", table_name="samples")
    op.drop_index("ix_samples_split_seq", table_name="samples")
    op.drop_index("ix_samples_split_priority", table_name="samples")
    op.drop_index("ix_samples_seq", table_name="samples")
    op.drop_index("ix_samples_pseudo_gt_version", table_name="samples")

    op.drop_table("samples")
    op.drop_table("priority_tree")
    op.drop_index("ix_models_status", table_name="models")
    op.drop_index("ix_models_kind", table_name="models")

    op.drop_table("models")
    op.drop_index("ix_logs_status", table_name="logs")
    op.drop_index("ix_logs_split", table_name="logs")

    op.drop_table("logs")
    op.drop_index("ix_jobs_claim", table_name="jobs")

    op.drop_table("jobs")
    op.drop_table("buffer_state")
