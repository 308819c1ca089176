"""jobs.recoveries: how often the reaper re-queued a job whose worker was lost; detection_lifts loses its
box columns (no per-detection 3D box is computed: the colony's box is the lifted geometry)

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-14
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None

# SQLite rebuilds a table to drop a column: keep it AUTOINCREMENT (0003), so ids are never reused.
_KEEP = {'sqlite_autoincrement': True}
_BOX = ('box_xmin', 'box_ymin', 'box_zmin', 'box_xmax', 'box_ymax', 'box_zmax')


def upgrade() -> None:
    with op.batch_alter_table('jobs', table_kwargs=_KEEP) as batch:
        batch.add_column(sa.Column('recoveries', sa.Integer(), nullable=False, server_default='0'))
    with op.batch_alter_table('detection_lifts', table_kwargs=_KEEP) as batch:
        for col in _BOX:
            batch.drop_column(col)


def downgrade() -> None:
    with op.batch_alter_table('detection_lifts', table_kwargs=_KEEP) as batch:
        for col in _BOX:  # the boxes are gone; zeros keep the NOT NULL columns valid
            batch.add_column(sa.Column(col, sa.Float(), nullable=False, server_default='0'))
    with op.batch_alter_table('jobs', table_kwargs=_KEEP) as batch:
        batch.drop_column('recoveries')
