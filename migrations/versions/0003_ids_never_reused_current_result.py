"""ids never reused (SQLite AUTOINCREMENT); a survey's current result (surveys.current_job_id)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14

SQLite hands a deleted row's id out again unless the table is AUTOINCREMENT, which only CREATE TABLE can say:
every table is rebuilt (batch "recreate", rows copied, ids kept) with `sqlite_autoincrement`. The copies start
the AUTOINCREMENT counters at the largest id present, so an id deleted before this migration may still come back
once; none deleted after it. PostgreSQL's SERIAL/BIGSERIAL sequences never go back: nothing to do there.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None

# Parents before children (rebuilt with foreign keys off, so the order only keeps the copies readable).
TABLES = ('labs', 'api_keys', 'sites', 'surveys', 'jobs', 'survey_files', 'detections', 'colonies',
          'detection_lifts', 'evaluation_reports')


def _sqlite() -> bool:
    return op.get_bind().dialect.name == 'sqlite'


def _foreign_keys_off() -> None:
    """DROP TABLE with foreign keys on would run the children's ON DELETE CASCADE: the rebuild would empty them.
    migrations/env.py turns them off before the transaction (inside one the pragma is ignored); refuse to go on
    if they are still on (a caller with its own connection and transaction)."""
    bind = op.get_bind()
    bind.exec_driver_sql('PRAGMA foreign_keys=OFF')
    if bind.exec_driver_sql('PRAGMA foreign_keys').scalar():
        raise RuntimeError('migration 0003 rebuilds the SQLite tables and needs foreign keys off '
                           '(PRAGMA foreign_keys=OFF before the migration transaction): refusing to lose rows')


def upgrade() -> None:
    if _sqlite():
        _foreign_keys_off()
        for table in TABLES:
            with op.batch_alter_table(table, recreate='always',
                                      table_kwargs={'sqlite_autoincrement': True}) as batch_op:
                if table == 'surveys':
                    batch_op.add_column(sa.Column('current_job_id', sa.Integer(), nullable=True))
                    batch_op.create_foreign_key('fk_surveys_current_job_id', 'jobs', ['current_job_id'], ['id'],
                                                ondelete='SET NULL')
        bad = op.get_bind().exec_driver_sql('PRAGMA foreign_key_check').fetchall()
        if bad:
            raise RuntimeError(f'foreign keys broken by the rebuild: {bad[:5]}')
    else:
        op.add_column('surveys', sa.Column('current_job_id', sa.Integer(), nullable=True))
        op.create_foreign_key('fk_surveys_current_job_id', 'surveys', 'jobs', ['current_job_id'], ['id'],
                              ondelete='SET NULL')


def downgrade() -> None:
    if _sqlite():
        _foreign_keys_off()
        with op.batch_alter_table('surveys', recreate='always') as batch_op:
            batch_op.drop_constraint('fk_surveys_current_job_id', type_='foreignkey')
            batch_op.drop_column('current_job_id')
        for table in TABLES:
            if table != 'surveys':
                with op.batch_alter_table(table, recreate='always') as batch_op:
                    pass
    else:
        op.drop_constraint('fk_surveys_current_job_id', 'surveys', type_='foreignkey')
        op.drop_column('surveys', 'current_job_id')
