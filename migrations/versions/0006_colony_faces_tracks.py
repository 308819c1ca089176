"""colonies.face_ids (the colony's mesh facets, zlib-compressed little-endian int32) and colonies.track_id
(the colony's identity across the site's surveys, set by compare jobs); colony_transitions (what a compare
job found between two surveys of a site)

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None

# SQLite may rebuild the table: keep it AUTOINCREMENT (0003), so ids are never reused.
_KEEP = {'sqlite_autoincrement': True}


def upgrade() -> None:
    with op.batch_alter_table('colonies', table_kwargs=_KEEP) as batch:
        batch.add_column(sa.Column('face_ids', sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column('track_id', sa.Integer(), nullable=True))
        batch.create_index('ix_colonies_site_track', ['site_id', 'track_id'])
    op.create_table(
        'colony_transitions',
        sa.Column('id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), nullable=False),
        sa.Column('job_id', sa.Integer(), nullable=False),
        sa.Column('site_id', sa.Integer(), nullable=False),
        sa.Column('survey_a_id', sa.Integer(), nullable=False),
        sa.Column('survey_b_id', sa.Integer(), nullable=False),
        sa.Column('type', sa.String(length=16), nullable=False),
        sa.Column('class_name', sa.String(length=200), nullable=False),
        sa.Column('colonies_a', sa.JSON(), nullable=False),
        sa.Column('colonies_b', sa.JSON(), nullable=False),
        sa.Column('area_a', sa.Float(), nullable=False),
        sa.Column('area_b', sa.Float(), nullable=False),
        sa.Column('detail', sa.JSON(), nullable=False),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['site_id'], ['sites.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['survey_a_id'], ['surveys.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['survey_b_id'], ['surveys.id'], ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id'),
        sqlite_autoincrement=True,
    )
    op.create_index('ix_colony_transitions_job', 'colony_transitions', ['job_id'])
    op.create_index('ix_colony_transitions_pair', 'colony_transitions', ['survey_a_id', 'survey_b_id'])


def downgrade() -> None:
    op.drop_index('ix_colony_transitions_pair', table_name='colony_transitions')
    op.drop_index('ix_colony_transitions_job', table_name='colony_transitions')
    op.drop_table('colony_transitions')
    with op.batch_alter_table('colonies', table_kwargs=_KEEP) as batch:
        batch.drop_index('ix_colonies_site_track')
        for col in ('track_id', 'face_ids'):
            batch.drop_column(col)
