"""Evaluation reports (written by evaluate jobs): JSON, Markdown and PNG plots."""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse, PlainTextResponse
from sqlalchemy import select

from services.api.deps import INT32_MAX, JobId, ReadKey, SessionDep, SettingsDep, load_job
from services.api.pages import Cursor, Limit, Order, Page, id_key
from services.api.schemas import ReportOut
from services.store.models import EvaluationReport, Site, Survey

router = APIRouter(tags=["reports"])
REPORTS = Order("reports", [id_key(EvaluationReport.id)])


def _resolve(path: str | None, storage_dir: Path) -> Path | None:
    if not path:
        return None
    p = Path(path)
    if not p.is_absolute():
        p = Path(storage_dir) / p
    return p if p.is_file() else None


def _out(r: EvaluationReport, storage_dir: Path) -> ReportOut:
    out = ReportOut.model_validate(r)
    out.has_markdown = _resolve(r.md_path, storage_dir) is not None
    out.plots = [Path(p).name for p in (r.png_paths or [])]
    return out


def _report(session, key, job_id: int) -> EvaluationReport:
    job = load_job(session, key, job_id)
    r = session.scalar(select(EvaluationReport).where(EvaluationReport.job_id == job.id))
    if r is None:
        raise HTTPException(404, detail=f"job {job_id} has no evaluation report")
    return r


@router.get("/reports", response_model=Page[ReportOut], summary="List evaluation reports (oldest first)")
def list_reports(session: SessionDep, key: ReadKey, settings: SettingsDep,
                 survey_id: int | None = Query(None, ge=1, le=INT32_MAX),
                 limit: Limit = 100, cursor: Cursor = None) -> Page[ReportOut]:
    q = (select(EvaluationReport).join(Survey, Survey.id == EvaluationReport.survey_id)
         .join(Site, Site.id == Survey.site_id).where(Site.lab_id == key.lab_id))
    if survey_id is not None:
        q = q.where(EvaluationReport.survey_id == survey_id)
    rows, nxt = REPORTS.page(session, q, cursor, limit)
    return Page[ReportOut](items=[_out(r, settings.storage_dir) for r in rows], next_cursor=nxt)


@router.get("/reports/{job_id}", response_model=ReportOut, summary="The evaluation report of a job (JSON)")
def get_report(job_id: JobId, session: SessionDep, key: ReadKey, settings: SettingsDep) -> ReportOut:
    return _out(_report(session, key, job_id), settings.storage_dir)


@router.get("/reports/{job_id}/markdown", response_class=PlainTextResponse, summary="The report as Markdown",
            responses={200: {"content": {"text/markdown": {}}}})
def get_report_markdown(job_id: JobId, session: SessionDep, key: ReadKey, settings: SettingsDep):
    r = _report(session, key, job_id)
    path = _resolve(r.md_path, settings.storage_dir)
    if path is None:
        raise HTTPException(404, detail=f"job {job_id}'s report has no Markdown file")
    return FileResponse(path, media_type="text/markdown; charset=utf-8")


@router.get("/reports/{job_id}/plots/{name}", response_class=FileResponse, summary="A PNG plot of the report",
            responses={200: {"content": {"image/png": {}}}})
def get_report_plot(job_id: JobId, name: str, session: SessionDep, key: ReadKey, settings: SettingsDep):
    r = _report(session, key, job_id)
    for p in r.png_paths or []:
        if Path(p).name == name:
            path = _resolve(p, settings.storage_dir)
            if path is not None:
                return FileResponse(path, media_type="image/png")
    raise HTTPException(404, detail=f"no plot {name!r} in job {job_id}'s report")
