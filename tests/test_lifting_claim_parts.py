"""The consensus claims in parts (core/lifting/claim_parts.py): combined parts equal the unsplit claims, and the
pipeline given them finds the same colonies, facets and measurements, on the `tiny` survey."""
from __future__ import annotations

import numpy as np
import pytest

from core.lifting.claim_parts import claim_images, combine_claims, image_chunks
from core.lifting.consensus import ConsensusParams, claim_facets
from core.lifting.lift import survey_cameras
from core.pipeline import run_pipeline
from core.survey import load_survey


@pytest.fixture(scope="module")
def tiny(tiny_dir):
    survey = load_survey(tiny_dir)
    return survey, survey.annotations.boxes_for()


def test_image_chunks_split_images_whole_and_balanced():
    ids = np.array([5, 5, 5, 1, 2, 2, 9, 9, 9, 9, 3, 7])
    chunks = image_chunks(ids, 5)
    assert len(chunks) == 3
    np.testing.assert_array_equal(np.concatenate(chunks), np.unique(ids))  # each image once, ascending
    sizes = [int(np.isin(ids, c).sum()) for c in chunks]
    assert sum(sizes) == len(ids) and max(sizes) <= 5
    (one,) = image_chunks(ids, 100)
    np.testing.assert_array_equal(one, np.unique(ids))
    assert len(image_chunks(np.array([4] * 10), 2)) == 1  # one image is never split
    assert image_chunks(np.zeros(0, np.int64), 3) == []
    with pytest.raises(ValueError):
        image_chunks(ids, 0)


def test_combined_parts_equal_unsplit_claims(tiny):
    survey, dets = tiny
    cams, p = survey_cameras(survey), ConsensusParams()
    whole = claim_facets(survey.mesh, survey.caster, cams, dets, p)
    chunks = image_chunks(dets.image_ids, max(1, len(dets) // 3))
    assert len(chunks) >= 3
    parts = [claim_images(survey.mesh, survey.caster, cams, dets, p, c) for c in reversed(chunks)]
    got = combine_claims(parts, len(dets), survey.mesh.n_faces)
    assert got.nnz == whole.nnz > 0
    assert (got != whole).nnz == 0
    np.testing.assert_array_equal(got.indptr, whole.indptr)
    np.testing.assert_array_equal(got.indices, whole.indices)
    with pytest.raises(ValueError, match="missing"):
        combine_claims(parts[1:], len(dets), survey.mesh.n_faces)
    with pytest.raises(ValueError, match="repeated"):
        combine_claims(parts + parts[:1], len(dets), survey.mesh.n_faces)


def test_pipeline_on_combined_claims_finds_the_same_colonies(tiny):
    survey, dets = tiny
    cams, p = survey_cameras(survey), ConsensusParams()
    parts = [claim_images(survey.mesh, survey.caster, cams, dets, p, c)
             for c in image_chunks(dets.image_ids, max(1, len(dets) // 4))]
    claims = combine_claims(parts, len(dets), survey.mesh.n_faces)
    want = run_pipeline(survey, dets, "consensus")
    got = run_pipeline(survey, dets, "consensus", claims=claims)
    assert len(want) == len(got) > 0
    for a, b in zip(want, got):
        assert (a.class_id, a.score) == (b.class_id, b.score)
        np.testing.assert_array_equal(a.face_ids, b.face_ids)
        np.testing.assert_array_equal(a.detection_indices, b.detection_indices)
        np.testing.assert_array_equal(a.box, b.box)
        assert a.measurements == b.measurements
