"""The review loop (issue 28): colonies' review columns (origin, version, review_status, retired_by_edit_id,
parent_ids, confidence, doubts), colony_edits (the stored record of every reviewer's edit), and a pipeline job's
choice of what happens to the edits of the result it replaces (jobs.carry_edits, jobs.carry_from_job_id)

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-22
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None

_KEEP = {'sqlite_autoincrement': True}  # SQLite rebuilds the table: keep ids never reused (0003)


def upgrade() -> None:
    op.create_table(
        'colony_edits',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('survey_id', sa.Integer(), nullable=False),
        sa.Column('job_id', sa.Integer(), nullable=True),
        sa.Column('kind', sa.String(length=16), nullable=False),
        sa.Column('key_id', sa.Integer(), nullable=True),
        sa.Column('lab_id', sa.Integer(), nullable=False),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('params', sa.JSON(), nullable=False),
        sa.Column('before', sa.JSON(), nullable=False),
        sa.Column('after', sa.JSON(), nullable=False),
        sa.Column('touched', sa.JSON(), nullable=False),
        sa.Column('note', sa.Text(), nullable=True),
        sa.Column('undone_at', sa.DateTime(timezone=True), nullable=True),
        sa.Column('undone_by_key_id', sa.Integer(), nullable=True),
        sa.Column('carried_from_id', sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(['survey_id'], ['surveys.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], ondelete='SET NULL'),
        sa.ForeignKeyConstraint(['lab_id'], ['labs.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['key_id'], ['api_keys.id'], ondelete='SET NULL'),
        sa.ForeignKeyConstraint(['undone_by_key_id'], ['api_keys.id'], ondelete='SET NULL'),
        sa.ForeignKeyConstraint(['carried_from_id'], ['colony_edits.id'], ondelete='SET NULL'),
        sa.PrimaryKeyConstraint('id'),
        sqlite_autoincrement=True,
    )
    op.create_index('ix_colony_edits_survey', 'colony_edits', ['survey_id', 'id'])
    op.create_index('ix_colony_edits_job', 'colony_edits', ['job_id', 'id'])
    with op.batch_alter_table('colonies', table_kwargs=_KEEP) as batch:
        batch.add_column(sa.Column('origin', sa.String(length=8), nullable=False, server_default='lifted'))
        batch.add_column(sa.Column('version', sa.Integer(), nullable=False, server_default='1'))
        batch.add_column(sa.Column('review_status', sa.String(length=12), nullable=False,
                                   server_default='unreviewed'))
        batch.add_column(sa.Column('retired_by_edit_id', sa.Integer(), nullable=True))
        batch.add_column(sa.Column('parent_ids', sa.JSON(), nullable=True))
        batch.add_column(sa.Column('confidence', sa.Float(), nullable=True))
        batch.add_column(sa.Column('doubts', sa.JSON(), nullable=True))
        batch.create_index('ix_colonies_job_retired', ['job_id', 'retired_by_edit_id'])
    with op.batch_alter_table('jobs', table_kwargs=_KEEP) as batch:
        batch.add_column(sa.Column('carry_edits', sa.Boolean(), nullable=True))
        batch.add_column(sa.Column('carry_from_job_id', sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('jobs', table_kwargs=_KEEP) as batch:
        batch.drop_column('carry_from_job_id')
        batch.drop_column('carry_edits')
    with op.batch_alter_table('colonies', table_kwargs=_KEEP) as batch:
        batch.drop_index('ix_colonies_job_retired')
        for c in ('doubts', 'confidence', 'parent_ids', 'retired_by_edit_id', 'review_status', 'version', 'origin'):
            batch.drop_column(c)
    op.drop_index('ix_colony_edits_job', table_name='colony_edits')
    op.drop_index('ix_colony_edits_survey', table_name='colony_edits')
    op.drop_table('colony_edits')
