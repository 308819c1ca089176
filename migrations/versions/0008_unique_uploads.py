"""survey_files: one row per (survey_id, kind, name), enforced by a unique index (issue 26 rows 1-2); survey scales
outside 1e-6..1e6 metres per unit dropped (row 5)

Concurrent uploads could each insert their row (two meshes, the same image twice, a detection set twice). Stored
duplicates are resolved first, keeping the newest row (highest id) of each (survey_id, kind, name); for a
detection set uploaded more than once, the detections kept are the newest row's `n_detections` detections of
the set with the highest ids (a set's rows are inserted in one batch after the older ones). Blobs that only a
removed row named stay in the store (the migration has no access to it); they are never read again.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-22
"""
from __future__ import annotations

import json

import sqlalchemy as sa
from alembic import op

revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def _dedupe_detections(conn) -> None:
    dup_sets = conn.execute(sa.text(
        "SELECT survey_id, name, MAX(id) AS newest FROM survey_files WHERE kind = 'detections' "
        "GROUP BY survey_id, name HAVING COUNT(*) > 1")).all()
    for survey_id, name, newest in dup_sets:
        meta = conn.execute(sa.text("SELECT meta FROM survey_files WHERE id = :id"), {"id": newest}).scalar()
        if isinstance(meta, str):
            meta = json.loads(meta)
        keep = int((meta or {}).get("n_detections") or 0)
        ids = [r[0] for r in conn.execute(sa.text(
            "SELECT id FROM detections WHERE survey_id = :s AND set_name = :n ORDER BY id DESC"),
            {"s": survey_id, "n": name})]
        drop = ids[keep:]
        for i in range(0, len(drop), 500):
            conn.execute(sa.text("DELETE FROM detections WHERE id IN :ids")
                         .bindparams(sa.bindparam("ids", expanding=True)), {"ids": drop[i:i + 500]})


def upgrade() -> None:
    conn = op.get_bind()
    _dedupe_detections(conn)
    conn.execute(sa.text(
        "DELETE FROM survey_files WHERE id NOT IN "
        "(SELECT newest FROM (SELECT MAX(id) AS newest FROM survey_files GROUP BY survey_id, kind, name) AS k)"))
    # a scale outside the documented range (core.units: 1e-6..1e6 metres per unit) made every read of the
    # lab's colonies fail (issue 26 row 5); such a scale is dropped (unknown: figures in model units)
    conn.execute(sa.text(
        "UPDATE surveys SET metres_per_unit = NULL, metres_per_unit_source = NULL WHERE metres_per_unit IS NOT NULL "
        "AND NOT (metres_per_unit >= 1e-6 AND metres_per_unit <= 1e6)"))
    op.drop_index('ix_survey_files_survey_kind', table_name='survey_files')
    op.create_index('uq_survey_files_survey_kind_name', 'survey_files', ['survey_id', 'kind', 'name'], unique=True)


def downgrade() -> None:
    op.drop_index('uq_survey_files_survey_kind_name', table_name='survey_files')
    op.create_index('ix_survey_files_survey_kind', 'survey_files', ['survey_id', 'kind', 'name'])
