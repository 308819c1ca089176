"""Integration fixtures: real API (uvicorn) and real Celery worker processes, per test module, against
either the machine's PostgreSQL + Redis (fresh database, unique Redis key prefix) or the embedded default
(SQLite + kombu's SQLAlchemy broker on a file)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from stack import make_stack  # noqa: E402,F401  (make_stack: shared with tests/hostile)


@pytest.fixture(scope="session")
def tiny_survey(tiny_dir, tmp_path_factory) -> dict:
    """A `tiny` synthetic survey (read-only), oracle detections (the annotations, score 1), their count."""
    dets_path, n = oracle_detections(tiny_dir, tmp_path_factory.mktemp("dets") / "oracle.json")
    return {"dir": tiny_dir, "detections": dets_path, "n_results": n}


def oracle_detections(survey_dir: Path, out: Path) -> tuple[Path, int]:
    """A COCO results file of the survey's annotations, score 1 (an oracle detector); (path, n results)."""
    ann = json.loads((Path(survey_dir) / "annotations.json").read_text())
    results = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 1.0}
               for a in ann["annotations"]]
    out.write_text(json.dumps(results))
    return out, len(results)


@pytest.fixture(scope="session")
def tiny_evolved(tiny_survey, synth_cache, tmp_path_factory) -> list[dict]:
    """`tiny_survey` and two later surveys of it (`synth evolve`: 2 years seed 3, then 1 year seed 7, as in
    docs/change.md's three-survey check), each with oracle detections; oldest first."""
    out, chain = tmp_path_factory.mktemp("evolved"), [tiny_survey]
    for k, (years, seed) in enumerate(((2.0, 3), (1.0, 7))):
        d = synth_cache.evolved(chain[-1]["dir"], years, seed)
        dets, n = oracle_detections(d, out / f"oracle{k + 1}.json")
        chain.append({"dir": d, "detections": dets, "n_results": n})
    return chain


@pytest.fixture(scope="session")
def expected_colonies(tiny_survey) -> dict:
    """Colonies of the in-process pipeline on the same inputs (consensus, tau 0.6)."""
    import numpy as np

    from core.boxes import Detections2D
    from core.pipeline import run_pipeline
    from core.survey import load_survey

    survey = load_survey(tiny_survey["dir"])
    res = json.loads(Path(tiny_survey["detections"]).read_text())
    b = np.array([r["bbox"] for r in res], dtype=float)
    dets = Detections2D([r["image_id"] for r in res], [r["category_id"] for r in res],
                        np.c_[b[:, :2], b[:, :2] + b[:, 2:]], [r["score"] for r in res])
    cols = run_pipeline(survey, dets, "consensus", 0.6)
    from collections import Counter

    return {"n": len(cols), "classes": Counter(c.class_name for c in cols)}
