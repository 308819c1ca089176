"""Migration 0008 runs on stored data that holds the duplicates of issue 26 rows 1-2: it keeps the newest row of
each (survey, kind, name) and the newest upload's detections of a duplicated set."""
from __future__ import annotations

import json
import uuid

import pytest
import sqlalchemy as sa

from services.store.db import make_engine, run_migrations


@pytest.fixture(params=["sqlite", "pg"])
def old_db(request, tmp_path):
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'old.db'}"
        return
    from stack import _pg_exec

    name = f"reeflift_m8_{uuid.uuid4().hex[:10]}"
    _pg_exec(f'CREATE DATABASE "{name}"')
    yield f"postgresql+psycopg2://postgres@127.0.0.1:5432/{name}"
    _pg_exec(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_0008_keeps_the_newest_duplicate(old_db):
    run_migrations(old_db, "0007")
    engine = make_engine(old_db)
    with engine.begin() as c:
        c.execute(sa.text("INSERT INTO labs (id, name, created_at) VALUES (1, 'l', CURRENT_TIMESTAMP)"))
        c.execute(sa.text("INSERT INTO sites (id, lab_id, name, created_at) VALUES (1, 1, 's', CURRENT_TIMESTAMP)"))
        c.execute(sa.text("INSERT INTO surveys (id, site_id, name, date, archived, created_at) "
                          "VALUES (1, 1, 's', '2024-05-01', false, CURRENT_TIMESTAMP)"))
        files = [("mesh", "mesh", {}), ("mesh", "mesh", {}), ("images", "a.jpg", {}), ("images", "a.jpg", {}),
                 ("images", "b.jpg", {}), ("detections", "same", {"n_detections": 3}),
                 ("detections", "same", {"n_detections": 2})]
        for i, (kind, name, meta) in enumerate(files, start=1):
            c.execute(sa.text("INSERT INTO survey_files (id, survey_id, kind, name, original_name, sha256, size, "
                              "warnings, meta, created_at) VALUES (:i, 1, :k, :n, :n, :sha, 1, '[]', :m, "
                              "CURRENT_TIMESTAMP)"), {"i": i, "k": kind, "n": name, "sha": f"{i:064x}",
                                                       "m": json.dumps(meta)})
        for i, score in enumerate([0.1, 0.1, 0.1, 0.2, 0.2], start=1):  # 3 of the first upload, 2 of the newest
            c.execute(sa.text("INSERT INTO detections (id, survey_id, set_name, image_name, class_id, x0, y0, x1, "
                              "y1, score) VALUES (:i, 1, 'same', 'a.jpg', 1, 0, 0, 1, 1, :s)"), {"i": i, "s": score})
    run_migrations(old_db)
    with engine.connect() as c:
        kept = c.execute(sa.text("SELECT id, kind, name FROM survey_files ORDER BY id")).all()
        scores = [r[0] for r in c.execute(sa.text("SELECT score FROM detections ORDER BY id"))]
        dup = sa.text("INSERT INTO survey_files (survey_id, kind, name, original_name, sha256, size, warnings, meta, "
                      "created_at) VALUES (1, 'mesh', 'mesh', 'x', :sha, 1, '[]', '{}', CURRENT_TIMESTAMP)")
        with pytest.raises(sa.exc.IntegrityError):
            c.execute(dup, {"sha": "f" * 64})
    engine.dispose()
    assert [tuple(r) for r in kept] == [(2, "mesh", "mesh"), (4, "images", "a.jpg"), (5, "images", "b.jpg"),
                                        (7, "detections", "same")]
    assert scores == [0.2, 0.2]
