"""Detection over many images fans out: a chord of `reeflift.detect_chunk` tasks (gpu queue), each writing
its images' detection rows (idempotently: delete that chunk's images' rows, insert), then
`reeflift.detect_done` (cpu queue) finishes the job or continues the pipeline. Every write is fenced by
the execution token of the job that fanned out."""
from __future__ import annotations
# Deferred imports: the detector (torch, torchvision) loads in the detection chunk tasks
# only, so a worker that never detects does not load it.

import json
from pathlib import Path

from celery import chord
from sqlalchemy import delete, func, insert, select

from core.errors import InputError
from services.jobkinds import parse_params
from services.settings import get_settings
from services.store.models import Detection, Job, SurveyFile
from services.worker import db
from services.worker.app import app
from services.worker.claim import run_fan_in, run_fenced_chunk
from services.worker.common import checkpoint_file, materialize, survey_site
from services.worker.lifting import lift_and_store
from services.worker.materialize import Materialized, link_blob, load_materialized, materialize_survey
from services.worker.progress import JobContext, add_chunk_progress
from services.worker.results import finish_job


def chunk_size() -> int:
    return get_settings().detect_chunk


def set_name_for(job: Job, params) -> str:
    return params.name or f"job{job.id}-detector"


def refuse_existing_set(job: Job, set_name: str) -> None:
    """Job outputs never overwrite inputs: a set that is not this job's own is refused."""
    with db.session() as s:
        owners = [(f.meta or {}).get("job_id") for f in s.scalars(select(SurveyFile).where(
            SurveyFile.survey_id == job.survey_id, SurveyFile.kind == "detections", SurveyFile.name == set_name))]
    if any(o != job.id for o in owners):
        raise InputError("params", "name", f"the survey already has a detection set {set_name!r}; "
                                           "a detect job writes a new set")


def _detect_end(then: str) -> float:
    return 0.5 if then == "pipeline" else 0.95


def start_detection(ctx: JobContext, job: Job, params, scratch: Path, then: str):
    """Detect on the survey's images (params.split: test/train/all), in parallel chunks, into a new set.
    params: DetectParams, or the LiftParams of a pipeline that detects first. then: "detect" (finish
    the job with the set) or "pipeline" (lift the new set)."""
    ckpt = checkpoint_file(job, "detector_checkpoint", "detector", params.detector)
    m, survey = materialize(ctx, job, scratch)
    from core.detection.surveyview import split_image_ids

    split = params.split
    ids = split_image_ids(survey, split)
    names = [survey.images[i].file_name for i in ids]
    set_name = set_name_for(job, params)
    refuse_existing_set(job, set_name)
    with db.session() as s:
        s.execute(delete(Detection).where(Detection.survey_id == job.survey_id, Detection.set_name == set_name))
        s.commit()
    size = chunk_size()
    chunks = [names[i:i + size] for i in range(0, len(names), size)] or [[]]
    ctx.log(f"detection on {len(names)} images in {len(chunks)} chunk(s) of up to {size}, set {set_name!r}")
    p = ctx.stage("detect", 0.1, _detect_end(then))
    if len(chunks) == 1:
        n = detect_images(job, ckpt, survey, names, set_name, params.score_threshold, scratch, progress=p,
                          should_cancel=ctx.should_cancel)
        ctx.log(f"{n} detections")
        return finish_detection(ctx, job, params, survey, set_name, then, m)
    ctx.flush(force=True)
    header = [app.signature("reeflift.detect_chunk", args=(job.id, ctx.token, i, len(chunks), chunk, set_name, then),
                            immutable=True, queue="gpu") for i, chunk in enumerate(chunks)]
    chord(header)(app.signature("reeflift.detect_done", args=(job.id, ctx.token, set_name, then), immutable=True,
                                queue="cpu"))
    ctx.log(f"fan-out: {len(chunks)} chunk tasks queued", flush=True)
    ctx.close()
    return "fanout"


def detect_images(job: Job, ckpt: SurveyFile, survey, names: list[str], set_name: str, score_threshold: float,
                  scratch: Path, progress=None, should_cancel=None) -> int:
    """Run the detector on `names` and replace those images' rows of the set. Returns the rows written."""
    from core.detection.checkpoint import load_detector
    from core.detection.predict import predict_images

    from core.io.detections import ImageTable

    table = ImageTable.from_survey(survey)
    found = (table.find(n) for n in names)
    ids = [r.id for r in found if r is not None and r.id in survey.images]
    # the checkpoint is linked under the job's scratch folder, so a killed job's copy is cleaned with it
    path = scratch / f"detector-{ckpt.id}{Path(ckpt.original_name).suffix or '.pt'}"
    link_blob(db.store(), ckpt.sha256, path)
    detector = load_detector(path, vocabulary=survey.vocabulary)
    dets = predict_images(detector, [(i, survey.images[i]) for i in ids], score_threshold=score_threshold,
                          progress=progress, should_cancel=should_cancel)
    vocab = survey.vocabulary
    rows = []
    for k in range(len(dets)):
        info = survey.images[int(dets.image_ids[k])]
        cid = int(dets.class_ids[k])
        try:
            cname = vocab.name(cid)
        except Exception:
            cname = None
        b = dets.boxes[k]
        rows.append({"survey_id": job.survey_id, "set_name": set_name, "image_name": str(info.file_name)[:500],
                     "class_id": cid, "class_name": cname, "x0": float(b[0]), "y0": float(b[1]),
                     "x1": float(b[2]), "y1": float(b[3]), "score": float(dets.scores[k])})
    with db.session() as s:  # idempotent per chunk: this chunk's images' rows are replaced
        for i in range(0, len(names), 500):
            s.execute(delete(Detection).where(Detection.survey_id == job.survey_id, Detection.set_name == set_name,
                                              Detection.image_name.in_(names[i:i + 500])))
        for i in range(0, len(rows), 5000):
            s.execute(insert(Detection), rows[i:i + 5000])
        s.commit()
    return len(rows)


def register_detection_set(s, job: Job, set_name: str) -> None:
    """A COCO results blob + `detections` survey file for the set, so later jobs can name it."""
    rows = s.execute(select(Detection.image_name, Detection.class_id, Detection.x0, Detection.y0, Detection.x1,
                            Detection.y1, Detection.score).where(Detection.survey_id == job.survey_id,
                                                                Detection.set_name == set_name)).all()
    results = [{"image_name": r.image_name, "category_id": r.class_id,
                "bbox": [r.x0, r.y0, r.x1 - r.x0, r.y1 - r.y0], "score": r.score} for r in rows]
    store = db.store()
    temp = store.new_temp(f"{set_name}.json")
    temp.write(json.dumps(results).encode())
    temp.close()
    sha = store.commit(temp)
    for f in s.scalars(select(SurveyFile).where(SurveyFile.survey_id == job.survey_id, SurveyFile.kind == "detections",
                                                SurveyFile.name == set_name)):
        if (f.meta or {}).get("job_id") == job.id:  # an earlier execution of this job registered it
            s.delete(f)
    s.add(SurveyFile(survey_id=job.survey_id, kind="detections", name=set_name, original_name=f"{set_name}.json",
                     sha256=sha, size=temp.size, warnings=[], meta={"n_detections": len(rows), "job_id": job.id}))


def finish_detection(ctx: JobContext, job: Job, params, survey, set_name: str, then: str,
                     m: Materialized | None = None):
    ctx.check()
    refuse_existing_set(job, set_name)
    if then == "pipeline":
        with db.session() as s:
            register_detection_set(s, job, set_name)
            s.commit()
        return lift_and_store(ctx, job, params, survey, set_name, m=m)
    survey_id, site_id = survey_site(job)
    with db.session() as s:
        register_detection_set(s, job, set_name)
        n = s.scalar(select(func.count()).select_from(Detection).where(
            Detection.survey_id == job.survey_id, Detection.set_name == set_name))
        finish_job(s, job.id, ctx.token, survey_id=survey_id, site_id=site_id,
                   message=f"finished: {n} detections in set {set_name!r}")


def run_chunk(job_id: int, token: str, index: int, n_chunks: int, names: list[str], set_name: str,
              then: str) -> dict:
    """One chunk of a fanned-out detection: writes its images' detection rows. Fenced by token."""

    def body(c: JobContext, job: Job, scratch: Path) -> dict:
        params = parse_params(job.kind, job.params)
        with db.session() as s:
            m = materialize_survey(s, db.store(), job.survey_id, scratch / "survey")
        survey = load_materialized(m)
        ckpt = checkpoint_file(job, "detector_checkpoint", "detector", params.detector)
        n = detect_images(job, ckpt, survey, names, set_name, params.score_threshold, scratch,
                          should_cancel=c.should_cancel)
        c.check()
        add_chunk_progress(job_id, token, (_detect_end(then) - 0.1) / n_chunks, 0.95,
                           f"chunk {index + 1}/{n_chunks}: {n} detections")
        return {"n": n}

    return run_fenced_chunk(job_id, token, index, f"detection chunk {index + 1}/{n_chunks}", body)


def run_done(job_id: int, token: str, set_name: str, then: str) -> str:
    """After every chunk: register the set, then finish the job or lift the set (pipeline)."""

    def body(ctx: JobContext, job: Job, params, scratch: Path) -> str | None:
        m, survey = materialize(ctx, job, scratch) if then == "pipeline" else (None, None)
        return finish_detection(ctx, job, params, survey, set_name, then, m)

    return run_fan_in(job_id, token, "detection chunks", "detect", body)
