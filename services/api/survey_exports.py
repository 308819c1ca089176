"""Exports of a survey's current result that other tools open: a TagLab project (one survey, or every surveyed
time point of a site with TagLab's correspondences), the survey mesh as PLY with per-face colony and track ids,
and one colony's facets as PLY or OBJ.

Rendering and file writing are CPU-bound: the routes are sync (FastAPI runs them in its threadpool), end their
database transaction before the heavy part, and at most RENDERS_AT_ONCE run at a time. Files are written under
the store's scratch folder and removed once sent."""
from __future__ import annotations
# Deferred imports: each export's writer (Open3D, rasterio, shapely) loads on its first
# request, so the API starts without them.

import shutil
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse
from sqlalchemy import func, select
from sqlalchemy.orm import Session, undefer
from starlette.background import BackgroundTask

from services.api.current import current_jobs
from services.store.current import mesh_newer_than, reviewed_result
from services.api.deps import (ColonyId, ReadKey, SessionDep, SiteId, StoreDep, SurveyId, load_colony, load_site,
                               load_survey)
from services.api.views import latest_file, load_stored_mesh
from services.store.changes import latest_compare, transitions_of
from services.store.faces import decode_face_ids
from services.store.files import LocalFileStore
from services.store.models import Colony, ColonyTransition, EvaluationReport, Survey
from services.worker.materialize import load_materialized, materialize_survey, scratch_root

router = APIRouter(tags=["exports"])

RENDERS_AT_ONCE = 2
MAX_PIXELS = 60_000_000  # per orthographic map: 60 Mpx of RGB is ~180 MB in memory while it is drawn
_renders = threading.BoundedSemaphore(RENDERS_AT_ONCE)
LINKED = ("same", "grow", "shrink")  # one-to-one transitions: their colonies start the maps' registration
ALIGN_SAMPLES = 15_000  # ICP samples per registration: ~3 mm RMS on `tiny` in ~3 s (compare's 60000: ~1 mm, 12 s)
ZIP = {200: {"content": {"application/zip": {}}}}
BINARY = {200: {"content": {"application/octet-stream": {}}}}


def unit_comment(survey: Survey) -> str:
    """The header line that says what a coordinate is in the mesh files written here."""
    if survey.metres_per_unit is None:
        return (f"units: mesh units of survey {survey.id}; scale unknown (no metres_per_unit: "
                "PATCH /surveys/{id} to set it)")
    return f"units: mesh units of survey {survey.id}; 1 unit = {survey.metres_per_unit:.9g} m (metres_per_unit)"


def _core_colony(row: Colony):
    from core.lifting.colony import Colony as CoreColony

    box = [row.xmin, row.ymin, row.zmin, row.xmax, row.ymax, row.zmax]
    return CoreColony(id=int(row.id), class_id=row.class_id, class_name=row.class_name, score=float(row.score),
                      box=box, face_ids=decode_face_ids(row.face_ids), detection_indices=[], image_ids=[])


def _result_job(session: Session, survey: Survey) -> int:
    job_id = current_jobs(session, [survey.id])[survey.id]
    if job_id is None:
        raise HTTPException(404, detail=f"survey {survey.id} has no result yet: run a pipeline job on it first")
    return job_id


def _result_rows(session: Session, job_id: int) -> list[Colony]:
    return list(session.scalars(select(Colony).options(undefer(Colony.face_ids)).where(*reviewed_result([job_id]))
                                .order_by(Colony.id)))


def _mesh_file(session: Session, survey: Survey):
    mesh = latest_file(session, survey.id, "mesh")
    if mesh is None:
        raise HTTPException(404, detail=f"survey {survey.id} has no mesh uploaded")
    return mesh


def _check_mesh_fits(session: Session, survey: Survey, job_id: int | None, n_faces: int, colonies) -> None:
    """409 when the colonies' facet ids are not facets of the stored mesh (a mesh uploaded after the job)."""
    top = max((int(c.face_ids.max()) for c in colonies if c.face_ids is not None and len(c.face_ids)), default=-1)
    newer = job_id is not None and mesh_newer_than(session, survey.id, job_id) is not None
    if top >= n_faces or newer:
        raise HTTPException(409, detail=f"survey {survey.id}'s mesh was uploaded after job {job_id}, whose colonies "
                                        f"index its facets (largest facet id {top}, mesh has {n_faces} faces): rerun "
                                        "the pipeline job on the current mesh")


def _scratch(store: LocalFileStore) -> Path:
    root = scratch_root(store.root)
    root.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix="export-", dir=root))


def _send(path: Path, folder: Path, media_type: str, filename: str, headers: dict | None = None) -> FileResponse:
    return FileResponse(path, media_type=media_type, filename=filename, headers=headers or {},
                        background=BackgroundTask(shutil.rmtree, folder, ignore_errors=True))


# -------------------------------------------------------------------------------------------- mesh PLY
@router.get("/surveys/{survey_id}/exports/mesh.ply", summary="The survey mesh with per-face colony_id and track_id",
            response_class=FileResponse, responses={**BINARY, 404: {"description": "no result, or no mesh"},
                                                    409: {"description": "the mesh changed after the result's job"}},
            description="Binary little-endian PLY of the stored survey mesh (mesh units and frame: a header "
                        "comment says the unit), face properties `label` (when the mesh has labels), `colony_id` "
                        "(colonies.id of the survey's current result; -1: no colony) and `track_id` (-1: unknown, "
                        "i.e. not set by a compare job). Box-only colonies have no facets: the `X-Reeflift-Box-Only` "
                        "header counts them and a header comment says so.")
def survey_mesh_ply(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey) -> FileResponse:
    from core.exchange.export import write_mesh_ply

    survey = load_survey(session, key, survey_id)
    job_id = _result_job(session, survey)
    mesh_file = _mesh_file(session, survey)
    rows = _result_rows(session, job_id)
    colonies = [_core_colony(r) for r in rows]
    track = {int(r.id): int(r.track_id) for r in rows if r.track_id is not None}
    labels, vocab = latest_file(session, survey.id, "labels"), latest_file(session, survey.id, "vocabulary")
    comments = [unit_comment(survey), f"survey {survey.id} {survey.name!r} {survey.date.isoformat()}, job {job_id}"]
    box_only = sum(c.face_ids is None for c in colonies)
    if box_only:
        comments.append(f"{box_only} box-only colonies of job {job_id} have no facets: no face carries their id")
    with _renders:
        mesh = load_stored_mesh(store, mesh_file, labels, vocab)
        _check_mesh_fits(session, survey, job_id, mesh.n_faces, colonies)
        session.commit()  # the transaction ends here: no connection held while the file is written
        folder = _scratch(store)
        out = folder / "mesh.ply"
        write_mesh_ply(out, mesh, colonies, track, comments=comments)
    return _send(out, folder, "application/octet-stream", f"survey-{survey.id}-colonies.ply",
                 {"X-Reeflift-Box-Only": str(box_only), "X-Reeflift-Job": str(job_id)})


# -------------------------------------------------------------------------------------------- one colony
def _colony_facets(colony_id: int, session: Session, store: LocalFileStore, key, fmt: str) -> FileResponse:
    from core.exchange.facets import write_facets_obj, write_facets_ply

    row = load_colony(session, key, colony_id)  # 404 unless the caller's lab's
    if row.face_ids is None:
        raise HTTPException(409, detail=f"colony {colony_id} is box-only (method {row.method!r}): it has no facets "
                                        "to export; rerun its survey with consensus, refine1 or refine2")
    survey = session.get(Survey, row.survey_id)
    mesh_file = _mesh_file(session, survey)
    labels, vocab = latest_file(session, survey.id, "labels"), latest_file(session, survey.id, "vocabulary")
    colony = _core_colony(row)
    comments = [unit_comment(survey), f"reeflift colony {row.id} ({row.class_name}) of survey {survey.id}, "
                f"job {row.job_id}: {len(colony.face_ids)} facets of the survey mesh, vertices renumbered"]
    with _renders:
        mesh = load_stored_mesh(store, mesh_file, labels, vocab)
        _check_mesh_fits(session, survey, row.job_id, mesh.n_faces, [colony])
        session.commit()
        folder = _scratch(store)
        out = folder / f"facets.{fmt}"
        (write_facets_ply if fmt == "ply" else write_facets_obj)(out, mesh, colony.face_ids, comments)
    media = "application/octet-stream" if fmt == "ply" else "text/plain; charset=utf-8"
    return _send(out, folder, media, f"colony-{row.id}.{fmt}",
                 {"X-Reeflift-Metres-Per-Unit": "unknown" if survey.metres_per_unit is None
                  else f"{survey.metres_per_unit:.9g}"})


FACETS_DOC = ("The colony's facets cut out of the survey mesh (vertices renumbered), in the survey's mesh units and "
              "frame, so the piece overlays the survey mesh; a header comment and `X-Reeflift-Metres-Per-Unit` say the "
              "unit (`unknown`: no scale). 409 for a box-only colony (no facets).")


@router.get("/colonies/{colony_id}/facets.ply", summary="One colony's facets as binary PLY", description=FACETS_DOC
            + " Face properties `face_id` (its id in the survey mesh) and `label`.", response_class=FileResponse,
            responses={**BINARY, 409: {"description": "box-only colony, or the mesh changed after its job"}})
def colony_facets_ply(colony_id: ColonyId, session: SessionDep, store: StoreDep, key: ReadKey) -> FileResponse:
    return _colony_facets(colony_id, session, store, key, "ply")


@router.get("/colonies/{colony_id}/facets.obj", summary="One colony's facets as Wavefront OBJ", description=FACETS_DOC,
            response_class=FileResponse, responses={200: {"content": {"text/plain": {}}},
                                                    409: {"description": "box-only colony, or the mesh changed"}})
def colony_facets_obj(colony_id: ColonyId, session: SessionDep, store: StoreDep, key: ReadKey) -> FileResponse:
    return _colony_facets(colony_id, session, store, key, "obj")


# -------------------------------------------------------------------------------------------- TagLab
def require_scale(surveys: list[Survey], why: str) -> None:
    """409 naming the surveys whose scale (metres_per_unit) is unknown."""
    no_scale = [s.id for s in surveys if s.metres_per_unit is None]
    if no_scale:
        raise HTTPException(409, detail=f"survey(s) {no_scale} have no scale (metres_per_unit unknown): {why}; "
                                        "set it with PATCH /surveys/{id} {\"metres_per_unit\": S}")


@dataclass
class _Map:
    survey: Survey
    job_id: int
    rows: list[Colony]


def _latest_transitions(session: Session, a: _Map, b: _Map) -> tuple[int | None, list[dict], str | None]:
    """(compare job, [{"type", "a", "b"}], why none) of the latest succeeded compare job of the pair (a, b),
    when its colonies are those of both current results."""
    found = latest_compare(session, a.survey.id, b.survey.id)
    if found is None:
        return None, [], "not compared (no compare job of this pair): no correspondences"
    job_id = found.job.id
    if (found.from_job, found.to_job) != (a.job_id, b.job_id):
        return job_id, [], (f"compare job {job_id} compared results {found.from_job} and {found.to_job}, not the "
                            f"current {a.job_id} and {b.job_id}: no correspondences; submit a compare job of the "
                            "current results")
    rows = transitions_of(session, job_id)
    ids_a, ids_b = {r.id for r in a.rows}, {r.id for r in b.rows}
    stale = [i for t in rows for i in t.colonies_a if i not in ids_a] + \
            [j for t in rows for j in t.colonies_b if j not in ids_b]
    if stale:
        return job_id, [], (f"compare job {job_id} compared other results than the current ones (colonies "
                            f"{sorted(stale)[:5]}...): no correspondences; submit a compare job of the current results")
    return job_id, [{"type": t.type, "a": list(t.colonies_a), "b": list(t.colonies_b)} for t in rows], None


def _compare_registration(session: Session, job_id: int | None) -> dict | None:
    """The registration a compare job stored with its report ({"transform": (4, 4) b -> a, "residual_rms"...},
    in survey a's mesh units), or None."""
    if job_id is None:
        return None
    report = session.scalar(select(EvaluationReport.report).where(EvaluationReport.job_id == job_id))
    reg = (report or {}).get("registration")
    return reg if reg and reg.get("transform") is not None else None


def _register(survey_a, survey_b, cols_a, cols_b, transitions: list[dict], scale_a: float, scale_b: float, k: int,
              notes: list[str], known: dict | None = None, job_id: int | None = None) -> np.ndarray:
    """(4, 4) mapping survey b's frame onto a's, so that map k+2 is drawn on map k+1's pixels: the compare job's
    own registration (`known`, which its correspondences were found with), else ICP on the meshes
    (core.change.registration, as `reeflift compare` registers, with fewer samples), started from a similarity
    fitted to the colonies the compare linked one to one, else from the two surveys' scale ratio."""
    from core.change.registration import register_meshes

    if known is not None:
        transform = np.asarray(known["transform"], dtype=np.float64)
        if transform.shape == (4, 4) and np.isfinite(transform).all():
            rms = known.get("residual_rms")
            notes.append(f"map{k + 2} drawn on map{k + 1} with compare job {job_id}'s registration"
                         + (f" (substrate residual RMS {rms * scale_a * 1000:.1f} mm)" if rms is not None else ""))
            return transform
    from core.exchange.export import align_by_links

    faces = [{c.id: c.face_ids for c in cols if c.face_ids is not None} for cols in (cols_a, cols_b)]
    links = [(t["a"][0], t["b"][0]) for t in transitions if t["type"] in LINKED]
    init, _, n = align_by_links(survey_a.mesh, faces[0], survey_b.mesh, faces[1], links)
    start = f"from {n} linked colonies' centroids" if init is not None else "from the surveys' scale ratio"
    if init is None:
        init = np.diag([scale_b / scale_a] * 3 + [1.0])
    reg = register_meshes(survey_b.mesh, survey_a.mesh, n_samples=ALIGN_SAMPLES, init=init)
    if not np.isfinite(reg.residual_rms):
        notes.append(f"map{k + 2}: ICP found no common substrate with map{k + 1}; drawn with the start ({start})")
        return init
    notes.append(f"map{k + 2} registered onto map{k + 1} by ICP on the meshes ({start}), substrate residual "
                 f"RMS {reg.residual_rms * scale_a * 1000:.1f} mm")
    return reg.transform


def _readme(maps: list[_Map], mm_per_px: float, summary: dict, notes: list[str]) -> bytes:
    lines = ["reeflift TagLab export", "", "Open project.json in TagLab (File > Open Project); ortho_mapN.tif are its maps "
             "and dem_mapN.tif their DEMs (GeoTIFFs in a local frame, metres: no CRS).",
             f"Pixel size: {mm_per_px:.6g} mm (map_px_to_mm_factor), from each survey's metres_per_unit.",
             "Regions: the colonies of each survey's current result. A TagLab region is one connected outline, so a",
             "colony seen from above in several parts is one region per part, of its class: the largest part has",
             "region id = reeflift colony id (colonies.id), the others ids above every colony id of the map; every",
             "part names its colony in its note, instance name (\"colony <id>\") and data.reeflift_colony_id.",
             "Correspondences list every part: a colony of k parts matched to one of m parts is k x m rows.", "",
             "Maps:"]
    for k, m in enumerate(maps):
        lines.append(f"  map{k + 1}: survey {m.survey.id} {m.survey.name!r} {m.survey.date.isoformat()}, "
                     f"job {m.job_id}, {len(m.rows)} colonies")
    lines += ["", f"{summary['colonies']} colonies in {summary['regions']} regions, {summary['rows']} correspondence "
              "rows.", "", "Notes:"]
    lines += [f"  - {n}" for n in notes + summary["notes"]] or ["  (none)"]
    return ("\n".join(lines) + "\n").encode()


def _taglab(session: Session, store: LocalFileStore, maps: list[_Map], mm_per_px: float, images: bool, name: str,
            notes: list[str] | None = None):
    import zipfile

    from core.exchange.export import taglab_export, taglab_frame

    notes = list(notes or [])
    require_scale([m.survey for m in maps], "TagLab needs map_px_to_mm_factor")
    for m in maps:
        n_box = sum(r.face_ids is None for r in m.rows)
        if n_box:
            notes.append(f"survey {m.survey.id}: box-only colonies (no facets, so no outline) not drawn: {n_box}")
    pairs = [_latest_transitions(session, a, b) for a, b in zip(maps, maps[1:])]
    for (a, b), (job, _, why) in zip(zip(maps, maps[1:]), pairs):
        notes.append(f"survey {a.survey.id} -> {b.survey.id}: " + (why or f"correspondences of compare job {job}"))
    folder = _scratch(store)
    try:
        with _renders:
            loaded = []
            for k, m in enumerate(maps):
                mat = materialize_survey(session, store, m.survey.id, folder / f"survey{k}")
                loaded.append(load_materialized(mat))
            for m in maps:
                _mesh_file(session, m.survey)  # 404 when a survey has no mesh
            colonies = [[_core_colony(r) for r in m.rows] for m in maps]
            for m, s, cols in zip(maps, loaded, colonies):
                _check_mesh_fits(session, m.survey, m.job_id, s.mesh.n_faces, cols)
            scales = [float(m.survey.metres_per_unit) for m in maps]
            known = [_compare_registration(session, job) if why is None else None for job, _, why in pairs]
            session.commit()  # everything is read: no connection held while the maps are drawn
            transforms = [_register(loaded[k], loaded[k + 1], colonies[k], colonies[k + 1], pairs[k][1],
                                    scales[k], scales[k + 1], k, notes, known[k], pairs[k][0])
                          for k in range(len(maps) - 1)]
            res = mm_per_px / 1000.0 / scales[0]
            grid = None
            if np.isfinite(res) and res > 0:  # else it underflowed (a tiny mm_per_px, or a huge metres_per_unit)
                try:
                    grid = taglab_frame(loaded, transforms, res)[3]
                except OverflowError:  # more pixels than a float counts
                    pass
            pixels = float(grid.width) * float(grid.height) if grid is not None else float("inf")
            if pixels > MAX_PIXELS:
                least = mm_per_px * np.sqrt(pixels / MAX_PIXELS) * 1.01
                size = f"{grid.width}x{grid.height} px maps" if grid is not None else "the maps"
                raise HTTPException(422, detail=[{"loc": ["query", "mm_per_px"], "type": "value_error",
                                                  "msg": f"{size} exceed {MAX_PIXELS} px; ask for mm_per_px >= "
                                                         + (f"{least:.3g}" if np.isfinite(least) else "a larger one")}])
            out = folder / "taglab.zip"
            summary = taglab_export(out, loaded, colonies, [m.survey.date.isoformat() for m in maps],
                                    [m.survey.name for m in maps], transforms, [p[1] for p in pairs], res=res,
                                    metres_per_unit=scales[0], images=images)
            with zipfile.ZipFile(out, "a", compression=zipfile.ZIP_DEFLATED) as z:
                z.writestr("README.txt", _readme(maps, mm_per_px, summary, notes))
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    headers = {"X-Reeflift-Maps": str(len(maps)), "X-Reeflift-Regions": str(summary["regions"]),
               "X-Reeflift-Colonies": str(summary["colonies"]),
               "X-Reeflift-Correspondences": str(summary["rows"]),
               "X-Reeflift-Uncompared-Pairs": str(sum(p[2] is not None for p in pairs))}
    return _send(out, folder, "application/zip", name, headers)


TAGLAB_DOC = ("A zip: `project.json` (a TagLab project: labels from the survey's vocabulary, one map per survey with "
              "its acquisition date and `map_px_to_mm_factor`, regions = the current result's colony outlines in the "
              "map's pixels, one region per connected outline part, the largest with region id = colonies.id, every "
              "part "
              "naming its colony in `data.reeflift_colony_id`; parts under a pixel left out and counted), one "
              "top-down orthographic PNG per map, `README.txt` (what was "
              "drawn, left out, aligned or not compared) and `reeflift_export.json`. 409 when a survey's scale is "
              "unknown (TagLab needs millimetres per pixel).")
MM_PER_PX = Query(5.0, gt=0, le=1000, description="ground size of an orthographic pixel, millimetres")
IMAGES = Query(True, description="colour the maps from the survey images (else label colours, faster)")


@router.get("/surveys/{survey_id}/exports/taglab", summary="The survey's colonies as a TagLab project (zip)",
            description=TAGLAB_DOC, response_class=FileResponse,
            responses={**ZIP, 404: {"description": "no current result"}, 409: {"description": "scale unknown"}})
def survey_taglab(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey,
                  mm_per_px: float = MM_PER_PX, images: bool = IMAGES) -> FileResponse:
    survey = load_survey(session, key, survey_id)
    job_id = _result_job(session, survey)
    return _taglab(session, store, [_Map(survey, job_id, _result_rows(session, job_id))], mm_per_px, images,
                   f"survey-{survey.id}-taglab.zip")


@router.get("/sites/{site_id}/exports/taglab", summary="Every surveyed time point of a site as one TagLab project",
            description=TAGLAB_DOC + " One map per non-archived survey with a current result, oldest first; between consecutive "
            "maps, TagLab's correspondences from the latest compare job of that pair (none, and README.txt and "
            "`X-Reeflift-Uncompared-Pairs` say so, when the pair was not compared). Each later map is drawn onto "
            "the earlier with that compare job's registration (else ICP on the meshes, started from the colonies "
            "the compare linked one to one) so that "
            "all maps share one pixel grid; README.txt gives each residual. 404 when no survey of the site has a result.",
            response_class=FileResponse, responses={**ZIP, 404: {"description": "no survey with a result"},
                                                    409: {"description": "a survey's scale is unknown"}})
def site_taglab(site_id: SiteId, session: SessionDep, store: StoreDep, key: ReadKey,
                mm_per_px: float = MM_PER_PX, images: bool = IMAGES) -> FileResponse:
    site = load_site(session, key, site_id)
    surveys = list(session.scalars(select(Survey).where(Survey.site_id == site.id, Survey.archived.is_(False))
                                   .order_by(Survey.date, Survey.id)))  # the site's chain (services/store/changes.py)
    jobs = current_jobs(session, [s.id for s in surveys])
    maps = [_Map(s, jobs[s.id], _result_rows(session, jobs[s.id])) for s in surveys if jobs[s.id] is not None]
    if not maps:
        raise HTTPException(404, detail=f"no survey of site {site.id} has a result yet: run pipeline jobs first")
    skipped = [f"survey {s.id} {s.name!r} {s.date.isoformat()}: no result yet, not in the project"
               for s in surveys if jobs[s.id] is None]
    return _taglab(session, store, maps, mm_per_px, images, f"site-{site.id}-taglab.zip", skipped)
