"""GeoTIFF maps of a survey's current result for GIS and TagLab: the orthomosaic (from the mesh and the survey
images), the DEM and the colony-id raster (core/exchange/geotiff.py), in the survey's CRS when its cameras
georeference it, else in a local frame the files' metadata describe. Rendered as the TagLab export renders
(sync routes, the transaction ended before the heavy part, at most RENDERS_AT_ONCE at a time, scratch files
removed once streamed); 409 when the survey's scale is unknown, as for the TagLab export."""
from __future__ import annotations

import shutil

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse

from core.exchange.geotiff import COLONY_NODATA, map_pixels, survey_maps, write_geotiff
from services.api.deps import ReadKey, SessionDep, StoreDep, SurveyId, load_survey
from services.api.survey_exports import (MAX_PIXELS, _check_mesh_fits, _core_colony, _mesh_file, _renders,
                                         _result_job, _result_rows, _scratch, _send, require_scale)
from services.worker.materialize import load_materialized, materialize_survey

router = APIRouter(tags=["exports"])

TIFF = {200: {"content": {"image/tiff": {}}}}
RES_MM = Query(5.0, gt=0, le=10_000, description="ground size of a pixel, millimetres")
IMAGES = Query(True, description="colour the orthomosaic from the survey images (else label colours, faster)")
DOC = ("A GeoTIFF (deflate, tiled) of the survey's current result at `res_mm` ground millimetres per pixel, north-up: "
       "in the survey's projected CRS (horizontal part of a compound one) when its markers or chunk transform "
       "georeference it, the WGS84 UTM zone of the survey for a geographic or geocentric CRS, else a local frame "
       "(no CRS; the ground plane normal to the survey's up, metres). Tags `REEFLIFT_FRAME`, `REEFLIFT_UNIT`, "
       "`REEFLIFT_HEIGHT_UNIT` say which. 409 when the survey's scale is unknown; 422 when the map would exceed "
       f"{MAX_PIXELS} pixels.")


def _geotiff(kind: str, survey_id: int, session, store, key, res_mm: float, images: bool) -> FileResponse:
    survey = load_survey(session, key, survey_id)
    require_scale([survey], "a ground resolution in millimetres needs it")
    job_id = _result_job(session, survey)
    rows = _result_rows(session, job_id)
    _mesh_file(session, survey)  # 404 without a mesh
    colonies = [_core_colony(r) for r in rows]
    folder = _scratch(store)
    try:
        with _renders:
            loaded = load_materialized(materialize_survey(session, store, survey.id, folder / "survey"))
            _check_mesh_fits(session, survey, job_id, loaded.mesh.n_faces, colonies)
            mpu = float(survey.metres_per_unit)
            session.commit()  # everything is read: no connection held while the map is drawn
            pixels = map_pixels(loaded, res_mm / 1000.0, mpu)
            if pixels > MAX_PIXELS:
                raise HTTPException(422, detail=[{"loc": ["query", "res_mm"], "type": "value_error",
                                                  "msg": f"{pixels} px exceed {MAX_PIXELS} px; ask for res_mm >= "
                                                         f"{res_mm * (pixels / MAX_PIXELS) ** 0.5 * 1.01:.3g}"}])
            maps = survey_maps(loaded, colonies, res_mm / 1000.0, mpu, images=images and kind == "ortho")
            out = folder / f"{kind}.tif"
            tags = {"REEFLIFT_SURVEY": survey.id, "REEFLIFT_JOB": job_id}
            if kind == "ortho":
                write_geotiff(out, maps.ortho, maps.grid, maps.frame, "orthomosaic (RGB)", extra_tags=tags)
            elif kind == "dem":
                write_geotiff(out, maps.dem, maps.grid, maps.frame, f"DEM (heights, {maps.frame.height_unit})",
                              nodata=float("nan"), extra_tags=tags)
            else:
                write_geotiff(out, maps.colonies, maps.grid, maps.frame, "colony ids (colonies.id of the topmost "
                              "facet; -1 none)", nodata=COLONY_NODATA, extra_tags=tags)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return _send(out, folder, "image/tiff", f"survey-{survey.id}-{kind}.tif",
                 {"X-Reeflift-Job": str(job_id), "X-Reeflift-Frame": "crs" if maps.frame.crs else "local"})


@router.get("/surveys/{survey_id}/exports/ortho.tif", summary="The survey's orthomosaic as a GeoTIFF",
            description=DOC + " Three uint8 bands (RGB): the survey images where a camera sees the surface, else "
            "label colours; black off the mesh.", response_class=FileResponse,
            responses={**TIFF, 404: {"description": "no result, or no mesh"}, 409: {"description": "scale unknown"}})
def survey_ortho_tif(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey,
                     res_mm: float = RES_MM, images: bool = IMAGES) -> FileResponse:
    return _geotiff("ortho", survey_id, session, store, key, res_mm, images)


@router.get("/surveys/{survey_id}/exports/dem.tif", summary="The survey's DEM as a GeoTIFF",
            description=DOC + " One float32 band: the height of the top surface (the CRS's vertical unit, "
            "ellipsoidal metres, or metres along up in the local frame); NaN off the mesh.",
            response_class=FileResponse,
            responses={**TIFF, 404: {"description": "no result, or no mesh"}, 409: {"description": "scale unknown"}})
def survey_dem_tif(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey,
                   res_mm: float = RES_MM) -> FileResponse:
    return _geotiff("dem", survey_id, session, store, key, res_mm, False)


@router.get("/surveys/{survey_id}/exports/colonies.tif", summary="The survey's colonies as a colony-id raster",
            description=DOC + " One int32 band: colonies.id of the current result's colony whose facet is the "
            "topmost at the pixel, -1 (nodata) where none is.", response_class=FileResponse,
            responses={**TIFF, 404: {"description": "no result, or no mesh"}, 409: {"description": "scale unknown"}})
def survey_colonies_tif(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey,
                        res_mm: float = RES_MM) -> FileResponse:
    return _geotiff("colonies", survey_id, session, store, key, res_mm, False)
