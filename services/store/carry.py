"""Carrying a survey's reviewed edits from one result job to another (`PUT /surveys/{id}/current` and pipeline
jobs with `carry_edits: true`): each edit still in force on the old result, oldest first, is re-applied to the new
result through the ordinary edit path (services/store/edits.py: the same validation, measuring and record, with
`carried_from_id` naming the original), its colonies found by facet overlap (core/review/carry.py). An edit that
cannot be carried is listed with the reason and stays with the old result, which keeps all its edits."""
from __future__ import annotations

from typing import Callable

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from core.errors import InputError
from core.review.carry import best_match, reshape_delta, split_parts
from services.store.current import reviewed_result
from services.store.edits import Conflict, FieldError, Geometry, apply_edit
from services.store.faces import decode_face_ids
from services.store.models import Colony, ColonyEdit, Job, SurveyFile


def mesh_of_job(session: Session, survey_id: int, job_id: int) -> int | None:
    """The id of the mesh upload a result job ran on (the latest one stored before the job was created)."""
    job = session.get(Job, job_id)
    if job is None:
        return None
    return session.scalar(select(func.max(SurveyFile.id)).where(
        SurveyFile.survey_id == survey_id, SurveyFile.kind == "mesh", SurveyFile.created_at <= job.created_at))


def edits_in_force(session: Session, job_id: int) -> list[ColonyEdit]:
    return list(session.scalars(select(ColonyEdit).where(ColonyEdit.job_id == job_id, ColonyEdit.undone_at.is_(None))
                                .order_by(ColonyEdit.id)))


def _live(session: Session, job_id: int) -> tuple[dict[int, np.ndarray], dict[int, int]]:
    rows = session.execute(select(Colony.id, Colony.face_ids, Colony.version)
                           .where(*reviewed_result([job_id]))).all()
    faces = {cid: decode_face_ids(f) for cid, f, _ in rows if f is not None}
    return faces, {cid: v for cid, _, v in rows}


def translate(edit: ColonyEdit, live: dict[int, np.ndarray], versions: dict[int, int], centroids: np.ndarray
              ) -> tuple[dict | None, str]:
    """The request that re-applies `edit` to the new result whose live colonies' facets are `live`, or (None,
    why it cannot be carried)."""
    p = dict(edit.params or {})
    matched = []
    for snap in edit.before:
        faces = snap.get("face_ids")
        if faces is None:
            return None, f"colony {snap['id']} has no facets to find it by"
        m, iou = best_match(np.asarray(faces, dtype=np.int64), live)
        if m is None:
            return None, f"no colony of the new result overlaps colony {snap['id']} (best facet IoU {iou:.2f})"
        matched.append(m)
    refs = [{"id": m, "version": versions[m]} for m in dict.fromkeys(matched)]
    kind = edit.kind
    if kind in ("confirm", "reject", "reclassify"):
        return {**p, "colonies": refs}, ""
    if kind == "merge":
        if len(refs) < 2:
            return None, f"the new result has colonies {[s['id'] for s in edit.before]} as one colony already ({refs[0]['id']})"
        return {**p, "colonies": refs}, ""
    if kind == "split":
        if p.get("cut") is not None:
            return {**p, "colonies": refs}, ""
        parts = split_parts(live[refs[0]["id"]], [np.asarray(s["face_ids"], np.int64) for s in edit.after], centroids)
        if len(parts) < 2:
            return None, f"the split's parts do not fall in two or more parts of colony {refs[0]['id']}"
        return {**p, "colonies": refs, "parts": [x.tolist() for x in parts]}, ""
    if kind == "add":
        if p.get("faces") is not None:
            m, _ = best_match(np.asarray(p["faces"], dtype=np.int64), live)
            if m is not None:
                return None, f"the new result has the added colony already (colony {m})"
        return {**p, "colonies": []}, ""
    if kind == "reshape":
        add, remove = reshape_delta(live[refs[0]["id"]], np.asarray(edit.after[0]["face_ids"], dtype=np.int64))
        if not len(add) and not len(remove):
            return None, f"colony {refs[0]['id']} of the new result has the reshaped facets already"
        return {"kind": "reshape", "colonies": refs, "add_faces": add.tolist(), "remove_faces": remove.tolist()}, ""
    return None, f"unknown edit kind {kind!r}"


def carry_edits(session: Session, *, survey_id: int, from_job: int, to_job: int, geometry: Callable[[], Geometry],
                class_id_of: Callable[[str], int], metres_per_unit: float | None) -> dict:
    """Re-apply the in-force edits of result `from_job` to result `to_job` (in the caller's transaction; each
    edit in a savepoint, so one that fails leaves nothing). Returns {"carried": [{"edit", "as"}],
    "not_carried": [{"edit", "kind", "reason"}]}."""
    edits = edits_in_force(session, from_job)
    out: dict = {"carried": [], "not_carried": []}
    if not edits:
        return out
    if mesh_of_job(session, survey_id, from_job) != mesh_of_job(session, survey_id, to_job):
        reason = f"jobs {from_job} and {to_job} ran on different meshes: facets cannot be matched"
        out["not_carried"] = [{"edit": e.id, "kind": e.kind, "reason": reason} for e in edits]
        return out
    geo = geometry()
    centroids = geo.mesh.face_centroids
    for e in edits:
        live, versions = _live(session, to_job)
        params, why = translate(e, live, versions, centroids)
        if params is None:
            out["not_carried"].append({"edit": e.id, "kind": e.kind, "reason": why})
            continue
        try:
            with session.begin_nested():
                new = apply_edit(session, survey_id=survey_id, job_id=to_job, key_id=e.key_id, lab_id=e.lab_id,
                                 kind=e.kind, params=params, note=e.note, class_id_of=class_id_of,
                                 geometry=lambda: geo, metres_per_unit=metres_per_unit)
                new.carried_from_id = e.id
                session.flush()
        except (FieldError, Conflict, InputError) as exc:
            msg = exc.msg if isinstance(exc, FieldError) else exc.detail if isinstance(exc, Conflict) else exc.problem
            out["not_carried"].append({"edit": e.id, "kind": e.kind, "reason": msg})
            continue
        out["carried"].append({"edit": e.id, "as": new.id})
    return out
