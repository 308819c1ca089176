"""colonies.outline (GeoJSON Polygon/MultiPolygon of the planar outline, holes kept), outline_area, perimeter

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-14
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None

# SQLite may rebuild the table: keep it AUTOINCREMENT (0003), so ids are never reused.
_KEEP = {'sqlite_autoincrement': True}


def upgrade() -> None:
    with op.batch_alter_table('colonies', table_kwargs=_KEEP) as batch:
        batch.add_column(sa.Column('outline', sa.JSON(), nullable=True))
        batch.add_column(sa.Column('outline_area', sa.Float(), nullable=True))
        batch.add_column(sa.Column('perimeter', sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('colonies', table_kwargs=_KEEP) as batch:
        for col in ('perimeter', 'outline_area', 'outline'):
            batch.drop_column(col)
