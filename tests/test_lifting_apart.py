"""Issue 24, third round: two parts of a consensus cluster kept apart when the views boxed them separately
(core/lifting/apart.py), on hand-built counts and on hand-built scenes with known answers."""
from __future__ import annotations

import numpy as np

from core.boxes import Detections2D
from core.lifting.apart import kept_apart, parts_kept_apart, view_evidence
from core.lifting.consensus import ConsensusParams, _group_components, _member_comp_counts, claim_facets
from core.lifting.lift import survey_cameras
from core.mesh import Mesh
from core.pipeline import run_pipeline
from test_lifting_helpers import POSITIONS, make_survey, oracle_boxes


def test_view_evidence_counts_images_that_boxed_two_parts_apart_or_whole():
    sizes = np.array([100, 50])
    # image 1: one box holds all of part 0, another most of part 1 -> apart
    # image 2: the same, but a third box holds both -> whole, not apart
    # image 3: one box holds both -> whole; image 4: one box holds part 0 only -> neither
    # image 5: two boxes, but the second holds too little of part 1 (its edge in view) -> neither
    counts = np.array([[100, 2], [5, 45], [90, 0], [0, 50], [80, 40], [95, 48], [70, 0], [100, 0], [3, 20]])
    image_ids = np.array([1, 1, 2, 2, 2, 3, 4, 5, 5])
    apart, whole = view_evidence(counts, image_ids, sizes, hold=0.6)
    assert apart.tolist() == [[0, 1], [1, 0]]
    assert whole.tolist() == [[0, 2], [2, 0]]
    assert kept_apart(apart, whole, min_views=1, ratio=0.5).tolist() == [[False, True], [True, False]]
    assert not kept_apart(apart, whole, min_views=1, ratio=0.6).any()  # 1 < 0.6 x 2
    assert not kept_apart(apart, whole, min_views=2, ratio=0.0).any()
    assert not kept_apart(apart, whole, min_views=0, ratio=0.0).any()  # 0: off


def test_group_components_never_chains_across_a_pair_kept_apart():
    # components 0 and 2 are two mounds, 1 a small patch between them that every detection claims
    sup = np.array([[1, 1, 0], [1, 1, 0], [0, 1, 1], [0, 1, 1], [1, 1, 1]], dtype=bool)
    assert len(set(_group_components(sup).tolist())) == 1  # without view evidence the patch chains them
    apart = np.zeros((3, 3), dtype=bool)
    apart[0, 2] = apart[2, 0] = True
    lab = _group_components(sup, apart)
    assert lab[0] != lab[2] and lab[1] in (lab[0], lab[2])
    # no evidence: the same as before
    assert _group_components(sup, np.zeros((3, 3), dtype=bool)).tolist() == _group_components(sup).tolist()


def _unwelded(mesh: Mesh) -> Mesh:
    """The mesh with each colony's facets on vertices of their own: no edge joins two colonies or a colony
    and the substrate, as in the synthetic surveys' SfM mesh (docs/lifting.md)."""
    col = mesh.face_properties["colony"]
    verts, faces = [mesh.vertices], mesh.faces.copy()
    n = len(mesh.vertices)
    for k in np.unique(col[col >= 0]):
        f = np.flatnonzero(col == k)
        used, inv = np.unique(mesh.faces[f], return_inverse=True)
        verts.append(mesh.vertices[used])
        faces[f] = n + inv.reshape(-1, 3)
        n += len(used)
    return Mesh(np.concatenate(verts), faces, mesh.face_labels.copy(), {"colony": col.copy()})


def _union(boxes: np.ndarray) -> np.ndarray:
    return np.r_[boxes[:, :2].min(axis=0), boxes[:, 2:].max(axis=0)]


def _as_boxed(survey, dets: Detections2D, plan: dict) -> Detections2D:
    """make_survey's detections of colonies 0 and 1 as a detector boxed them: per image `plan` says
    "one" (a box over both), "0" or "1" (that colony's box only: the other missed) or, by default,
    "two" (a box each)."""
    colony = np.array([a["colony_id"] for a in survey.annotations.annotations])  # make_survey: one box each
    keep = np.ones(len(dets), dtype=bool)
    extra = []
    for image_id, how in plan.items():
        pair = np.flatnonzero((dets.image_ids == image_id) & np.isin(colony, (0, 1)))
        assert len(pair) == 2
        if how == "one":
            keep[pair] = False
            extra.append((image_id, int(dets.class_ids[pair[0]]), _union(dets.boxes[pair])))
        elif how in ("0", "1"):
            keep[pair[colony[pair] != int(how)]] = False
    ids = np.r_[dets.image_ids[keep], [e[0] for e in extra]]
    cls = np.r_[dets.class_ids[keep], [e[1] for e in extra]]
    boxes = np.concatenate([dets.boxes[keep], np.array([e[2] for e in extra]).reshape(-1, 4)])
    return Detections2D(ids, cls, boxes, np.full(len(ids), 0.9))


def test_two_touching_mounds_boxed_as_one_in_most_views_are_kept_apart_by_the_views_that_boxed_them_apart():
    """Two touching same-class mounds (separate mesh parts, as in the synthetic surveys); seven of nine views
    boxed them as one, two boxed them separately. A cluster holding the one-box detections and both mounds
    (what the association makes on the surveys when the mounds' other boxes land in it too) regroups its
    parts into one colony, as every member claims both; the two views that boxed them apart keep the
    mounds apart, and a small patch between them (a bled facet or two) joins one of them, not both.
    (This clean scene does not reach such a cluster by itself: there the separate boxes form their own
    cluster; the test builds the cluster from the scene's own claims and asks the regrouping.)"""
    blobs = ((1.6, 2.0, 0.45, 0.4, 1), (2.4, 2.0, 0.45, 0.35, 1))
    survey, dets = make_survey(blobs, POSITIONS)
    survey.mesh = _unwelded(survey.mesh)
    mesh = survey.mesh
    boxed = _as_boxed(survey, dets, {k: "one" for k in range(1, 8)})
    params = ConsensusParams()
    claims = claim_facets(mesh, survey.caster, survey_cameras(survey), boxed, params)
    col = mesh.face_properties["colony"]
    members = np.flatnonzero((boxed.image_ids <= 7) & (boxed.class_ids == 1))
    assert len(members) == 7
    faces = np.unique(claims[members].indices)
    faces = faces[col[faces] >= 0]
    n_comp, lab = mesh.component_labels(faces)
    mound = np.array([np.bincount(col[faces[lab == k]]).argmax() for k in range(n_comp)])
    assert sorted(set(mound.tolist())) == [0, 1]
    sup = _member_comp_counts(claims, members, faces, lab, n_comp) > 0
    assert len(set(_group_components(sup).tolist())) == 1  # every member claims both: one colony
    apart = parts_kept_apart(claims.tocsc(), boxed.class_ids, boxed.image_ids, 1, faces, lab, n_comp,
                             params.apart_views, params.apart_ratio, params.apart_hold)
    groups = _group_components(sup, apart)
    assert len(set(groups.tolist())) == 2
    size = np.bincount(lab, minlength=n_comp)
    for g in set(groups.tolist()):
        held = np.bincount(mound[groups == g], weights=size[groups == g], minlength=2)
        assert held.max() / held.sum() > 0.95  # one mound each
    # asked for three views (only two boxed them apart), the parts regroup as before
    three = parts_kept_apart(claims.tocsc(), boxed.class_ids, boxed.image_ids, 1, faces, lab, n_comp, 3,
                             params.apart_ratio, params.apart_hold)
    assert len(set(_group_components(sup, three).tolist())) == 1


def test_one_colony_of_two_parts_seen_whole_stays_one():
    """One colony of two separate parts (two blobs with one colony id). Seen whole by every view (a box
    over both parts), consensus makes it one colony. When one view's detector split it into a box per part,
    it stays one colony with both parts: that one image is not enough to keep the parts apart (the default
    asks for two images; asked for one, the regrouping would cut it)."""
    blobs = ((1.55, 2.0, 0.35, 0.3, 1), (2.45, 2.0, 0.35, 0.3, 1))
    survey, _ = make_survey(blobs, POSITIONS)
    survey.mesh = _unwelded(survey.mesh)
    mesh = survey.mesh
    part = mesh.face_properties["colony"].copy()
    whole, split = [], None
    for k, cam in enumerate(survey.cameras.values()):
        boxes = np.array([b for _, _, b in oracle_boxes(mesh, cam)])  # a box per part
        whole.append(_union(boxes))
        if k == 4:
            split = boxes
    n = len(whole)
    col = mesh.face_properties["colony"]
    col[col == 1] = 0  # one colony, two parts
    dets = Detections2D(np.arange(1, n + 1), np.ones(n, int), np.array(whole), np.full(n, 0.9))
    cols = run_pipeline(survey, dets, "consensus", measure=False)
    assert len(cols) == 1
    assert min(np.isin(np.flatnonzero(part == k), cols[0].face_ids).mean() for k in (0, 1)) > 0.8

    others = np.arange(n) != 4
    ids = np.r_[np.arange(1, n + 1)[others], 5, 5]  # image 5 boxed each part instead
    both = Detections2D(ids, np.ones(len(ids), int), np.concatenate([np.array(whole)[others], split]),
                        np.full(len(ids), 0.9))
    cols = run_pipeline(survey, both, "consensus", measure=False)
    assert len(cols) == 1
    assert min(np.isin(np.flatnonzero(part == k), cols[0].face_ids).mean() for k in (0, 1)) > 0.8
    # the box over one part, a cluster of its own that the view test drops, would take that part's facets
    # (relative vote 1 against the whole boxes' 8 of 9) and lose them with it, but for lone_yield
    lost = run_pipeline(survey, both, "consensus", measure=False, consensus_params=ConsensusParams(lone_yield=False))
    assert len(lost) == 1
    assert min(np.isin(np.flatnonzero(part == k), lost[0].face_ids).mean() for k in (0, 1)) < 0.1

    params = ConsensusParams()
    claims = claim_facets(mesh, survey.caster, survey_cameras(survey), both, params)
    members = np.arange(n - 1)  # the whole boxes
    faces = np.unique(claims[members].indices)
    faces = faces[part[faces] >= 0]
    n_comp, lab = mesh.component_labels(faces)
    sup = _member_comp_counts(claims, members, faces, lab, n_comp) > 0
    args = (claims.tocsc(), both.class_ids, both.image_ids, 1, faces, lab, n_comp)
    one_view = parts_kept_apart(*args, params.apart_views, params.apart_ratio, params.apart_hold)
    assert not one_view.any()
    assert len(set(_group_components(sup, one_view).tolist())) == 1
    cut = parts_kept_apart(*args, 1, 0.0, params.apart_hold)
    assert len(set(_group_components(sup, cut).tolist())) == 2
