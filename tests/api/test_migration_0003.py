"""Migration 0003 on a database that has data: the SQLite table rebuild keeps every row, id and link (no
cascade fires), and afterwards a deleted row's id is not handed out again; surveys gain `current_job_id`."""
from __future__ import annotations

import pytest
from sqlalchemy import text

ROWS = [
    "INSERT INTO labs (id, name, created_at) VALUES (1, 'a', '2024-01-01')",
    "INSERT INTO sites (id, lab_id, name, created_at) VALUES (4, 1, 's', '2024-01-01')",
    "INSERT INTO surveys (id, site_id, name, date, archived, created_at) VALUES (6, 4, 's', '2024-01-01', false, '2024-01-01')",
    "INSERT INTO jobs (id, survey_id, kind, params, state, progress, log, attempts, cancel_requested, created_at, "
    "updated_at) VALUES (8, 6, 'pipeline', '{}', 'succeeded', 1, '', 1, false, '2024-01-01', '2024-01-01')",
    "INSERT INTO colonies (id, survey_id, site_id, job_id, method, class_id, class_name, score, box_xmin, box_ymin, "
    "box_zmin, box_xmax, box_ymax, box_zmax, cx, cy, cz, surface_area, planar_area, height, created_at) "
    "VALUES (11, 6, 4, 8, 'consensus', 2, 'Orbicella', 0.9, 0, 0, 0, 1, 1, 1, 0.5, 0.5, 0.5, 1, 1, 1, '2024-01-01')",
]


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_upgrade_keeps_rows_and_stops_id_reuse(kind, tmp_path, database_factory):
    from services.store.db import make_engine, run_migrations

    url, drop = database_factory(kind, tmp_path)  # at head; go back to 0001 and forward again with data in
    engine = make_engine(url)
    try:
        from alembic import command
        from alembic.config import Config
        from pathlib import Path

        root = Path(__file__).resolve().parents[2]
        cfg = Config(str(root / "alembic.ini"))
        cfg.set_main_option("script_location", str(root / "migrations"))
        cfg.attributes["url"] = url
        command.downgrade(cfg, "0001")
        with engine.begin() as c:
            for sql in ROWS:
                c.execute(text(sql))
        run_migrations(url)
        with engine.begin() as c:
            assert c.execute(text("SELECT id, job_id, survey_id FROM colonies")).all() == [(11, 8, 6)]
            assert c.execute(text("SELECT id, current_job_id FROM surveys")).all() == [(6, None)]
            c.execute(text("UPDATE surveys SET current_job_id = 8"))
            no_id = ROWS[-1].replace("(id, ", "(").replace("VALUES (11, ", "VALUES (")
            newest = c.execute(text(no_id + " RETURNING id")).scalar()
            c.execute(text(f"DELETE FROM colonies WHERE id = {newest}"))
            assert c.execute(text(no_id + " RETURNING id")).scalar() > newest
            c.execute(text("DELETE FROM jobs WHERE id = 8"))  # the current job goes: the survey falls back
            assert c.execute(text("SELECT current_job_id FROM surveys")).scalar() is None
    finally:
        engine.dispose()
        drop()
