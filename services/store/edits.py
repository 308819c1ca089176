"""Reviewers' edits of a survey's result (issue 28): each edit a stored record (`colony_edits`) with the colonies
before and after, applied to the `colonies` rows in one transaction with its optimistic-concurrency check.

Concurrency: every colony an edit acts on is first *claimed* with
`UPDATE colonies SET version = version + 1 WHERE id = :id AND version = :seen AND retired_by_edit_id IS NULL`,
the transaction's first write. On PostgreSQL the UPDATE locks the row until commit and re-checks the WHERE against
a concurrent committed change (so the second of two reviewers matches no row); on SQLite the first write takes the
database's write lock and sees the latest commit. A claim that matches nothing rolls back the whole edit and says
why (409 naming the newer edit, or the edit that retired the colony): never a lost update.

Geometry (merge, split, add, reshape) is recomputed by core/review/ops.py, in mesh units like every stored colony.
In-place kinds (confirm, reclassify, reshape) keep the colony's id; reject, merge and split *retire* their inputs
(`retired_by_edit_id`), merge, split and add insert new rows (`parent_ids` = their inputs). Undo restores the
`before` snapshots and retires what the edit made, provided no later edit that is still in force used them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from sqlalchemy import func, insert, select, update
from sqlalchemy.orm import Session, undefer

from core.errors import InputError
from services.store.colony_rows import colony_row
from services.store.current import reviewed_result
from services.store.faces import core_colony, decode_face_ids, encode_face_ids
from services.store.models import Colony, ColonyEdit, DetectionLift, Survey, utcnow
from core.names import image_name_keys

# Columns a snapshot keeps (all but the row's creation time); `face_ids` as a list of ints.
_SKIP = {"created_at"}
# What geometry replaces on a reshaped row (identity, provenance and review columns are the edit's business).
_KEEP_ON_RESHAPE = {"survey_id", "site_id", "job_id", "method", "class_id", "class_name", "score", "n_views"}


class FieldError(Exception):
    """A request field is wrong: 422 with `loc` (["body", "colonies", 0, "id"]) and `msg`."""

    def __init__(self, loc: list, msg: str):
        super().__init__(msg)
        self.loc, self.msg = loc, msg


class Conflict(Exception):
    """The edit collides with another reviewer's (409): `detail` and extra fields (`newer_edit`, `dependants`)."""

    def __init__(self, detail: str, **extra):
        super().__init__(detail)
        self.detail, self.extra = detail, extra


@dataclass
class Geometry:
    """What the geometric edits need of the survey: its mesh (core Mesh), the up direction the pipeline measured
    with, the vocabulary, and for an add-by-box the loaded core Survey (cameras, image ids, ray caster)."""

    mesh: Any
    up: np.ndarray
    survey: Any = None


def class_lookup(vocab) -> Callable[[str], int]:
    """name -> class id in the core Vocabulary `vocab`; FieldError on `class_name` for a name it lacks."""
    def class_id_of(name: str) -> int:
        try:
            return int(vocab.id(name))
        except KeyError:
            raise FieldError(["body", "class_name"], f"class {name!r} is not in the survey's vocabulary (one of "
                                                     f"{', '.join(vocab.name(i) for i in vocab.ids if i != 0)})") from None
    return class_id_of


# ------------------------------------------------------------------------------------------ snapshots
def _columns() -> list[str]:
    return [a.key for a in Colony.__mapper__.column_attrs if a.key not in _SKIP]


def snapshot(row: Colony) -> dict:
    """A stored colony as JSON (mesh units; facet ids as a list, so an undo restores them exactly)."""
    out = {}
    for k in _columns():
        v = getattr(row, k)
        if k == "face_ids":
            v = None if v is None else decode_face_ids(v).tolist()
        out[k] = v
    return out


def _restore(row: Colony, snap: dict) -> None:
    for k in _columns():
        if k in ("id", "version") or k not in snap:
            continue
        v = snap[k]
        setattr(row, k, encode_face_ids(v) if k == "face_ids" else v)


def public(snap: dict) -> dict:
    """A snapshot without its facet list (an API client asks the mesh view for facets)."""
    return {k: v for k, v in snap.items() if k != "face_ids"}


# ------------------------------------------------------------------------------------------ claiming
def latest_edit_touching(session: Session, survey_id: int, colony_id: int) -> int | None:
    """The newest edit of the survey that acted on or made colony `colony_id` (an undo counts as its edit)."""
    rows = session.execute(select(ColonyEdit.id, ColonyEdit.touched).where(ColonyEdit.survey_id == survey_id)
                           .order_by(ColonyEdit.id.desc())).all()
    for eid, touched in rows:
        if colony_id in set((touched or {}).get("inputs", [])) | set((touched or {}).get("outputs", [])):
            return eid
    return None


def claim(session: Session, survey_id: int, job_id: int, refs: list[tuple[int, int]], field: str = "colonies"
          ) -> list[Colony]:
    """Bump the version of each (colony id, version seen) in `refs`, in order, or raise (FieldError / Conflict)
    without having written anything the caller keeps (it rolls back). Returns the rows, facets loaded."""
    for i, (cid, seen) in enumerate(refs):
        res = session.execute(update(Colony).where(
            Colony.id == cid, Colony.survey_id == survey_id, Colony.job_id == job_id, Colony.version == seen,
            Colony.retired_by_edit_id.is_(None)).values(version=Colony.version + 1)
            .execution_options(synchronize_session=False))
        if res.rowcount == 1:
            continue
        row = session.get(Colony, cid, populate_existing=True)
        if row is None or row.survey_id != survey_id:
            raise FieldError(["body", field, i, "id"], f"colony {cid} is not a colony of survey {survey_id}")
        if row.job_id != job_id:
            raise FieldError(["body", field, i, "id"], f"colony {cid} belongs to job {row.job_id}'s result, not "
                                                       f"to the survey's current result (job {job_id})")
        if row.retired_by_edit_id is not None:
            raise Conflict(f"colony {cid} was retired by edit {row.retired_by_edit_id} (rejected, merged or split)",
                           newer_edit=row.retired_by_edit_id)
        newer = latest_edit_touching(session, survey_id, cid)
        raise Conflict(f"colony {cid} is at version {row.version}, not {seen}: edit {newer} changed it since",
                       newer_edit=newer, version=row.version)
    ids = [cid for cid, _ in refs]
    rows = {r.id: r for r in session.scalars(select(Colony).options(undefer(Colony.face_ids))
                                             .where(Colony.id.in_(ids)).execution_options(populate_existing=True))}
    return [rows[cid] for cid in ids]


# ------------------------------------------------------------------------------------------ applying
def _faces_in_range(faces, n_faces: int, loc: list) -> np.ndarray:
    a = np.asarray(faces, dtype=np.int64).reshape(-1)
    bad = np.flatnonzero(a >= n_faces)
    if len(bad):
        raise FieldError([*loc, int(bad[0])], f"facet {int(a[bad[0]])} is out of range: the survey's mesh has "
                                              f"{n_faces} facets (ids 0..{n_faces - 1})")
    return a


def _new_row(session: Session, c, template: dict, *, origin: str, parents: list[int], job_method: str) -> Colony:
    vals = colony_row(c, survey_id=template["survey_id"], site_id=template["site_id"], job_id=template["job_id"],
                      method=job_method)
    if not len(c.image_ids):  # rebuilt from rows, which keep no detections: the views are not known
        vals["n_views"] = None
    row = Colony(**vals, origin=origin, version=1, review_status="edited", parent_ids=parents, confidence=None,
                 doubts=[])
    session.add(row)
    return row


def _copy_lifts(session: Session, from_ids: list[int], to_ids: list[int], job_id: int) -> None:
    """The new colonies keep the detections that supported their inputs (their image crops in the web page)."""
    dets = sorted(set(session.scalars(select(DetectionLift.detection_id).where(DetectionLift.colony_id.in_(from_ids)))))
    rows = [{"detection_id": d, "job_id": job_id, "colony_id": t} for t in to_ids for d in dets]
    if rows:
        session.execute(insert(DetectionLift), rows)


def _job_method(session: Session, job_id: int) -> str:
    return session.scalar(select(Colony.method).where(Colony.job_id == job_id).limit(1)) or "review"


def apply_edit(session: Session, *, survey_id: int, job_id: int, key_id: int, lab_id: int, kind: str, params: dict,
               note: str | None, class_id_of: Callable[[str], int], geometry: Callable[[], Geometry],
               metres_per_unit: float | None) -> ColonyEdit:
    """Apply one edit (`params`: the validated request body) to the survey's current result `job_id` and store
    its record, in the session's transaction (the caller commits, or rolls back on an exception).

    class_id_of(name) -> class id, or raises FieldError; geometry() loads the mesh (called only by kinds that
    need it, before anything is claimed, so no row stays locked while a mesh loads)."""
    refs = [(int(c["id"]), int(c["version"])) for c in params.get("colonies") or []]
    class_id = class_id_of(params["class_name"]) if params.get("class_name") else None
    geo = geometry() if kind in ("merge", "split", "add", "reshape") else None

    rows = claim(session, survey_id, job_id, refs)
    before = []
    for r, (_, seen) in zip(rows, refs):
        snap = snapshot(r)
        snap["version"] = seen
        before.append(snap)
    edit = ColonyEdit(survey_id=survey_id, job_id=job_id, kind=kind, key_id=key_id, lab_id=lab_id,
                      created_at=utcnow(), params=params, note=note, before=before, after=[], touched={})
    session.add(edit)
    session.flush()  # its id: retired rows point at it
    template = before[0] if before else {"survey_id": survey_id, "site_id": None, "job_id": job_id}
    if template["site_id"] is None:
        template["site_id"] = session.get(Survey, survey_id).site_id
    made: list[Colony] = []
    changed: list[Colony] = []
    try:
        if kind == "confirm":
            for r in rows:
                r.review_status = "confirmed"
            changed = rows
        elif kind == "reject":
            pass  # retired below, with merge's and split's inputs
        elif kind == "reclassify":
            for r in rows:
                r.class_name, r.class_id = params["class_name"], class_id
                r.review_status = "edited"
                r.origin = "edited" if r.origin == "lifted" else r.origin
            changed = rows
        else:
            from core.review import ops  # review-core's edit operations (pure; imported where geometry is edited)

            made, changed = _geometric(session, ops, kind, params, rows, geo, class_id, edit, template,
                                       metres_per_unit, job_method=_job_method(session, job_id))
    except InputError as e:
        raise FieldError(["body", e.element], e.problem) from None
    if kind in ("reject", "merge", "split"):
        for r in rows:
            r.retired_by_edit_id = edit.id
    session.flush()
    if made:
        _copy_lifts(session, [r.id for r in rows], [m.id for m in made], job_id)
    outs = changed + made
    edit.after = [snapshot(r) for r in outs]
    edit.touched = {"inputs": [r.id for r in rows], "outputs": [r.id for r in outs]}
    session.flush()
    return edit


def _geometric(session, ops, kind, params, rows, geo: Geometry, class_id, edit, template, metres_per_unit, *,
               job_method: str):
    """merge / split / add / reshape -> (new rows, rows changed in place)."""
    mesh, up = geo.mesh, geo.up
    n = int(len(mesh.faces))
    cores = []
    for i, r in enumerate(rows):
        faces = decode_face_ids(r.face_ids)
        if faces is None:
            raise FieldError(["body", "colonies", i, "id"], f"colony {r.id} has no facets (a box-only colony); "
                                                            "only confirm, reject and reclassify apply to it")
        if len(faces) and faces[-1] >= n:
            raise FieldError(["body", "colonies", i, "id"], f"colony {r.id} names facet {int(faces[-1])} but the "
                                                            f"survey's mesh has {n}: the mesh changed since its job")
        cores.append(core_colony(r, faces))
    if kind == "merge":
        cname = params.get("class_name")
        merged = ops.merge(mesh, cores, up, class_id=class_id if cname else None, class_name=cname)
        return [_new_row(session, merged, template, origin="edited", parents=[r.id for r in rows],
                         job_method=rows[0].method)], []
    if kind == "split":
        if params.get("parts") is not None:
            parts = [_faces_in_range(p, n, ["body", "parts", k]) for k, p in enumerate(params["parts"])]
            pieces = ops.split_by_faces(mesh, cores[0], parts, up)
        else:
            line = np.asarray(params["cut"], dtype=np.float64)
            if metres_per_unit:  # the cut is drawn in the survey's output units; the mesh is in its own
                line = line / metres_per_unit
            pieces = ops.split_by_line(mesh, cores[0], line, up)
        return [_new_row(session, p, template, origin="edited", parents=[rows[0].id], job_method=rows[0].method)
                for p in pieces], []
    if kind == "add":
        if params.get("faces") is not None:
            faces = _faces_in_range(params["faces"], n, ["body", "faces"])
            c = ops.colony_from_faces(mesh, faces, class_id, params["class_name"], up)
        else:
            c = _lift_box(ops, geo, params["box"], class_id, params["class_name"])
        return [_new_row(session, c, template, origin="added", parents=[], job_method=job_method)], []
    # reshape
    add = _faces_in_range(params.get("add_faces") or [], n, ["body", "add_faces"])
    rem = _faces_in_range(params.get("remove_faces") or [], n, ["body", "remove_faces"])
    c = ops.reshape(mesh, cores[0], up, add_faces=add, remove_faces=rem)
    r = rows[0]
    vals = colony_row(c, survey_id=r.survey_id, site_id=r.site_id, job_id=r.job_id, method=r.method)
    for k, v in vals.items():
        if k not in _KEEP_ON_RESHAPE:
            setattr(r, k, v)
    r.review_status = "edited"
    r.origin = "edited" if r.origin == "lifted" else r.origin
    return [], [r]


def _lift_box(ops, geo: Geometry, box: dict, class_id: int, class_name: str):
    survey, image = geo.survey, box["image"]
    stem = image_name_keys(image)[2]
    match = [i for i, im in survey.images.items() if im.file_name == image or image_name_keys(im.file_name)[2] == stem]
    if not match:
        known = any(n == image or image_name_keys(n)[2] == stem for n in survey.image_names.values())
        raise FieldError(["body", "box", "image"], f"image {image!r} has no aligned camera in the survey's cameras"
                         if known else f"the survey has no image {image!r}")
    x, y, w, h = box["bbox"]
    return ops.lift_box(geo.mesh, survey.caster, survey.camera(match[0]), np.array([x, y, x + w, y + h]), class_id,
                        class_name, geo.up)


# ------------------------------------------------------------------------------------------ undo
def dependants(session: Session, edit: ColonyEdit) -> list[int]:
    """Later edits still in force that acted on a colony `edit` made or changed."""
    outs = set((edit.touched or {}).get("outputs", []))
    if not outs:
        return []
    rows = session.execute(select(ColonyEdit.id, ColonyEdit.touched).where(
        ColonyEdit.survey_id == edit.survey_id, ColonyEdit.id > edit.id, ColonyEdit.undone_at.is_(None))
        .order_by(ColonyEdit.id)).all()
    return [eid for eid, t in rows if outs & set((t or {}).get("inputs", []))]


def _refuse_if_dependants(session: Session, edit: ColonyEdit) -> None:
    deps = dependants(session, edit)
    if deps:
        raise Conflict(f"edit {edit.id} cannot be undone: later edits {deps} act on colonies it made or changed; "
                       "undo them first", dependants=deps)


def undo_edit(session: Session, edit: ColonyEdit, key_id: int) -> ColonyEdit:
    """Undo `edit` (in the caller's transaction): 409 (Conflict) when undone already or when later edits still in
    force depend on it; restores its inputs as they were and retires what it made (a concurrent edit of those
    rows makes the claim fail: 409, nothing written)."""
    if edit.undone_at is not None:
        raise Conflict(f"edit {edit.id} was undone already", newer_edit=edit.id)
    inputs = (edit.touched or {}).get("inputs", [])
    after = {s["id"]: s for s in edit.after}
    if edit.job_id is not None and after:
        # claim what the edit left at the versions they have now; the dependants are checked after the claim, so
        # an edit committed meanwhile is either seen below or blocked on (then refused by) the claim
        now = dict(session.execute(select(Colony.id, Colony.version).where(Colony.id.in_(list(after)))).all())
        try:
            claim(session, edit.survey_id, edit.job_id, [(cid, now.get(cid, 0)) for cid in after], field="after")
        except Conflict:  # retired by a later edit: say which edits to undo first
            _refuse_if_dependants(session, edit)
            raise
    _refuse_if_dependants(session, edit)
    if edit.kind in ("reject", "merge", "split"):
        for cid in inputs:
            res = session.execute(update(Colony).where(Colony.id == cid, Colony.retired_by_edit_id == edit.id)
                                  .values(retired_by_edit_id=None, version=Colony.version + 1)
                                  .execution_options(synchronize_session=False))
            if res.rowcount != 1:
                raise Conflict(f"colony {cid} is no longer retired by edit {edit.id}", newer_edit=edit.id)
    rows = {r.id: r for r in session.scalars(select(Colony).options(undefer(Colony.face_ids)).where(
        Colony.id.in_(list(after))).execution_options(populate_existing=True))} if after else {}
    before = {s["id"]: s for s in edit.before}
    for cid, r in rows.items():
        if cid in before:  # changed in place: back as it was (its version stays increased)
            _restore(r, before[cid])
        else:  # made by the edit: out of the reviewed result
            r.retired_by_edit_id = edit.id
    edit.undone_at = utcnow()
    edit.undone_by_key_id = key_id
    session.flush()
    return edit


# ------------------------------------------------------------------------------------------ queries
def edits_page(session: Session, survey_id: int, *, colony_id: int | None = None, before_id: int | None = None,
               limit: int = 50) -> tuple[list[ColonyEdit], int | None]:
    """The survey's edits newest first (those that acted on or made `colony_id` when given), `limit` per page
    from below edit id `before_id`. Returns (edits, the next page's `before_id` or None)."""
    q = select(ColonyEdit).where(ColonyEdit.survey_id == survey_id)
    if before_id is not None:
        q = q.where(ColonyEdit.id < before_id)
    q = q.order_by(ColonyEdit.id.desc())
    if colony_id is None:
        rows = list(session.scalars(q.limit(limit + 1)))
    else:
        rows = []
        for e in session.scalars(q):
            t = e.touched or {}
            if colony_id in t.get("inputs", []) or colony_id in t.get("outputs", []):
                rows.append(e)
                if len(rows) > limit:
                    break
    more = len(rows) > limit
    rows = rows[:limit]
    return rows, (rows[-1].id if more and rows else None)


def edits_on(session: Session, job_id: int) -> int:
    """How many edits in force a result has (undone ones do not count)."""
    return int(session.scalar(select(func.count()).select_from(ColonyEdit).where(
        ColonyEdit.job_id == job_id, ColonyEdit.undone_at.is_(None))) or 0)


def review_progress(session: Session, job_id: int) -> dict:
    """{"reviewed", "total"}: the reviewed result's colonies a reviewer confirmed, edited or made, plus those
    rejected (counted in both)."""
    live = reviewed_result([job_id])
    total = int(session.scalar(select(func.count()).select_from(Colony).where(*live)) or 0)
    done = int(session.scalar(select(func.count()).select_from(Colony).where(
        *live, Colony.review_status != "unreviewed")) or 0)
    rejected = int(session.scalar(select(func.count()).select_from(Colony).join(
        ColonyEdit, ColonyEdit.id == Colony.retired_by_edit_id).where(
        Colony.job_id == job_id, ColonyEdit.kind == "reject", ColonyEdit.undone_at.is_(None))) or 0)
    return {"reviewed": done + rejected, "total": total + rejected}

