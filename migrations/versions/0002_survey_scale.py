"""survey scale: metres per mesh unit and where it came from

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op


revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('surveys', schema=None) as batch_op:
        batch_op.add_column(sa.Column('metres_per_unit', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('metres_per_unit_source', sa.String(length=200), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('surveys', schema=None) as batch_op:
        batch_op.drop_column('metres_per_unit_source')
        batch_op.drop_column('metres_per_unit')
