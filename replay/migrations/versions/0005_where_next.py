"""Where-next maps: the tiles of what a world-model version does not know, per log, with their scores, so the API
answers the top K from one index scan instead of sampling the model per request.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "where_next_maps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("model_version", sa.String(length=64), nullable=False),
        sa.Column("tile_m", sa.Double(), nullable=False),
        sa.Column("visit_scale", sa.Double(), nullable=False),
        sa.Column("logs", sa.Integer(), nullable=False),
        sa.Column("states", sa.Integer(), nullable=False),
        sa.Column("complete", sa.Boolean(), nullable=False),
        sa.Column("info", sa.JSON(), nullable=False),
        sa.Column("computed_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_where_next_maps_model_version", "where_next_maps", ["model_version"], unique=False)
    op.create_table(
        "where_next_tiles",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("map_id", sa.Integer(), nullable=False),
        sa.Column("log_id", sa.Integer(), nullable=False),
        sa.Column("ix", sa.Integer(), nullable=False),
        sa.Column("iy", sa.Integer(), nullable=False),
        sa.Column("score", sa.Double(), nullable=False),
        sa.Column("entropy_sum", sa.Double(), nullable=False),
        sa.Column("cells", sa.Integer(), nullable=False),
        sa.Column("visits", sa.Integer(), nullable=False),
        sa.Column("state_ids", sa.JSON(), nullable=False),
        sa.Column("nearest_state_id", sa.Integer(), nullable=True),
        sa.Column("pose_x", sa.Double(), nullable=True),
        sa.Column("pose_y", sa.Double(), nullable=True),
        sa.Column("pose_yaw", sa.Double(), nullable=True),
        sa.ForeignKeyConstraint(["map_id"], ["where_next_maps.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_where_next_tiles_map_score", "where_next_tiles", ["map_id", "score"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_where_next_tiles_map_score", table_name="where_next_tiles")
    op.drop_table("where_next_tiles")
    op.drop_index("ix_where_next_maps_model_version", table_name="where_next_maps")
    op.drop_table("where_next_maps")
