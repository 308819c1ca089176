"""A consensus pipeline over a large detection set fans its claims out (consensus step 1: each detection's rays,
then the region it claims, image by image; the job log's `lift` and `claims` stages): a chord of `reeflift.lift_chunk` tasks (cpu
queue), each over whole images (core.lifting.claim_parts.image_chunks, `REEFLIFT_LIFT_CHUNK` detections
each), then `reeflift.lift_done` (services/worker/lifting.py run_lift_done), which combines the parts in
detection order and runs association, measurement, scoring and storage exactly as the unsplit lift.

A worker process loads the survey once per execution and keeps it (`Held`) from task to task of that execution:
the process that fans out keeps the survey it lifted from, another process's first chunk materialises and loads
it (into a folder of its own, removed with it), later chunks there and the done task reuse it. Each chunk
writes its part, `part-NNNN.npz` (rows, csr claims,
the fingerprint of the survey files and detection rows it used), atomically (written aside, then renamed)
under the job's scratch folder in a folder named after the execution token: a redelivered chunk rewrites
the same file, a later execution of the job never reads an earlier one's parts. The done task checks
every part is there and was claimed on the files of the survey it lifts. The scratch folder must therefore be
on storage every worker shares (`REEFLIFT_SCRATCH_DIR`; by default under `REEFLIFT_STORAGE_DIR`, which
the workers share anyway). Every write is fenced by the token of the execution that fanned out.
"""
from __future__ import annotations
# Deferred imports: the claims (Open3D's raycaster) load with the first lift chunk, so a worker starts light.

import hashlib
import json
import os
import time
import uuid
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from celery import chord
from scipy import sparse

from core.errors import InputError
from services.job_params import consensus_params
from services.jobkinds import parse_params
from services.settings import get_settings
from services.store.models import Job
from services.worker import db
from services.worker.app import app
from services.worker.claim import run_fenced_chunk
from services.worker.common import load_detection_set
from services.worker.materialize import Materialized, job_scratch, load_materialized, materialize_survey, remove_scratch
from services.worker.progress import JobContext, add_chunk_progress

STAGE = "claim_chunks"  # not core's "claims": the reaper allows a fan-out stage 10 x the stale time
# the job's fraction over the claims: the lift spans 0.15-0.7 (lifting.py), consensus's claims its first 0.45
CLAIMS_START, CLAIMS_END = 0.15, 0.4


def lift_chunks(dets) -> list[np.ndarray] | None:
    """Image chunks of the set's claims when it is worth fanning out (more detections than
    `REEFLIFT_LIFT_CHUNK`, on more than one image), else None."""
    from core.lifting.claim_parts import image_chunks

    per = get_settings().lift_chunk
    if per <= 0 or len(dets) <= per:
        return None
    chunks = image_chunks(dets.image_ids, per)
    return chunks if len(chunks) > 1 else None


def parts_dir(job_id: int, token: str) -> Path:
    return job_scratch(db.store().root, job_id) / f"claims-{hashlib.sha1(token.encode()).hexdigest()[:12]}"


def fingerprint(m: Materialized, det_ids: np.ndarray, n_faces: int) -> dict:
    """What a part was claimed on: the mesh, labels and cameras blobs, the facet count and the detection rows."""
    return {**{k: (m.files[k].sha256 if k in m.files else None) for k in ("mesh", "labels", "cameras")},
            "n_faces": int(n_faces), "n_detections": int(len(det_ids)),
            "detections_crc32": zlib.crc32(np.ascontiguousarray(det_ids, dtype=np.int64).tobytes())}


def start_lift_fanout(ctx: JobContext, job: Job, set_name: str, dets, det_ids: np.ndarray, chunks: list[np.ndarray],
                      m: Materialized | None = None, survey=None) -> str:
    """Queue the chord of claim chunks and the done task; the job goes on in them. With the survey this task
    loaded (m, survey), this worker process keeps it for the chunks and the done task it runs next."""
    ctx.stage(STAGE, max(ctx.fraction, CLAIMS_START), CLAIMS_END)  # the chunks add CLAIMS_END - CLAIMS_START
    if m is not None:
        hold((job.id, ctx.token, set_name), Held(m, survey, dets, fingerprint(m, det_ids, survey.mesh.n_faces)))
    ctx.log(f"lift fan-out: claims of {len(dets)} detections on {sum(len(c) for c in chunks)} images in "
            f"{len(chunks)} chunk tasks", flush=True)
    header = [app.signature("reeflift.lift_chunk", args=(job.id, ctx.token, i, len(chunks), [int(x) for x in c],
                                                         set_name), immutable=True, queue="cpu")
              for i, c in enumerate(chunks)]
    chord(header)(app.signature("reeflift.lift_done", args=(job.id, ctx.token, set_name, len(chunks)), immutable=True,
                                queue="cpu"))
    ctx.close()
    return "fanout"


@dataclass
class Held:
    """An execution's survey kept in a worker process between its tasks: loading it (survey folder, mesh,
    cameras, detections; then the BVH and label components) costs about 1.5 s of CPU on `standard`, which each
    chunk, and the done task, would pay again."""
    m: Materialized
    survey: object
    dets: object
    fp: dict  # fingerprint(m, detection rows, facets)
    comp: np.ndarray | None = None  # label components, with the BVH built, once a chunk needed them
    folder: Path | None = None  # a chunk's own survey folder, removed with the entry (None: the job's scratch)


# (job id, token, set name) -> Held: one at a time per process, kept from the task that fans out (or this process's
# first chunk) through its chunks to the done task; `drop_held` at every other task's start and after the done task.
_HELD: dict[tuple, Held] = {}


def drop_held() -> None:
    for h in _HELD.values():
        if h.folder is not None:
            remove_scratch(h.folder)
    _HELD.clear()


def hold(key: tuple, held: Held) -> None:
    drop_held()
    _HELD[key] = held


def held_survey(job_id: int, token: str, set_name: str) -> Held | None:
    """The execution's survey held by this process, if its folder is still there (the lift's scoring may read it)."""
    h = _HELD.get((job_id, token, set_name))
    return h if h is not None and h.m.root.is_dir() else None


def _held(job: Job, token: str, set_name: str) -> Held:
    """The execution's survey, detections, fingerprint and label components, loaded once per worker process."""
    from core.lifting.consensus import label_components

    key = (job.id, token, set_name)
    h = _HELD.get(key)
    if h is None:
        drop_held()
        folder = job_scratch(db.store().root, job.id).with_name(f"job-{job.id}-held-{uuid.uuid4().hex[:6]}")
        try:
            with db.session() as s:
                m = materialize_survey(s, db.store(), job.survey_id, folder / "survey")
            survey = load_materialized(m)
            dets, det_ids, _ = load_detection_set(job.survey_id, set_name, survey)
        except BaseException:
            remove_scratch(folder)
            raise
        h = Held(m, survey, dets, fingerprint(m, det_ids, survey.mesh.n_faces), folder=folder)
        hold(key, h)
    if h.comp is None:
        h.survey.caster.cast(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))  # the BVH, built here once
        h.comp = label_components(h.survey.mesh)
    return h


def run_lift_chunk(job_id: int, token: str, index: int, n_chunks: int, image_ids: list[int], set_name: str) -> dict:
    """One chunk: the claims of the set's detections on `image_ids`, written as part `index`."""
    from core.lifting.claim_parts import claim_images
    from core.lifting.consensus_params import ConsensusParams
    from core.lifting.lift import survey_cameras

    def body(c: JobContext, job: Job, scratch: Path) -> dict:
        t0, cpu0 = time.perf_counter(), time.process_time()
        params = parse_params(job.kind, job.params)
        h = _held(job, token, set_name)
        survey, dets, fp, comp = h.survey, h.dets, h.fp, h.comp
        c.check()
        t1, cpu1 = time.perf_counter(), time.process_time()
        rows, claims = claim_images(survey.mesh, survey.caster, survey_cameras(survey), dets,
                                    consensus_params(params.consensus) or ConsensusParams(),
                                    np.asarray(image_ids, dtype=np.int64), comp=comp, progress=lambda f: c.check())
        write_part(parts_dir(job_id, token) / f"part-{index:04d}.npz", rows, claims, fp)
        t2, cpu2 = time.perf_counter(), time.process_time()
        # process_time: this worker process's CPU (every thread), so a busy machine shows as wall > CPU
        add_chunk_progress(job_id, token, (CLAIMS_END - CLAIMS_START) / n_chunks, CLAIMS_END,
                           f"lift chunk {index + 1}/{n_chunks}: {len(rows)} detections on {len(image_ids)} images "
                           f"(survey {t1 - t0:.1f} s, CPU {cpu1 - cpu0:.1f} s; claims {t2 - t1:.1f} s, "
                           f"CPU {cpu2 - cpu1:.1f} s; pid {os.getpid()})")
        return {"n": int(len(rows))}

    return run_fenced_chunk(job_id, token, index, f"lift chunk {index + 1}/{n_chunks}", body)


def write_part(path: Path, rows: np.ndarray, claims: sparse.csr_matrix, fp: dict) -> None:
    """rows (R,) int64 and their claims (R, F) csr, atomically (a reader sees the whole file or none)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}-{uuid.uuid4().hex[:6]}.npz")
    np.savez(tmp, rows=rows.astype(np.int64), indptr=claims.indptr, indices=claims.indices,
             shape=np.array(claims.shape, dtype=np.int64), fingerprint=np.array(json.dumps(fp, sort_keys=True)))
    os.replace(tmp, path)


def read_parts(job_id: int, token: str, n_chunks: int, expected: dict) -> list[tuple[np.ndarray, sparse.csr_matrix]]:
    """The chunks' parts; an error naming the chunk when one is missing or was claimed on other inputs."""
    folder = parts_dir(job_id, token)
    out = []
    for k in range(n_chunks):
        path = folder / f"part-{k:04d}.npz"
        if not path.is_file():
            raise RuntimeError(f"lift chunk {k + 1}/{n_chunks} left no claims in the job's scratch folder: every "
                               "worker must share REEFLIFT_SCRATCH_DIR (by default under REEFLIFT_STORAGE_DIR)")
        with np.load(path) as z:
            if json.loads(str(z["fingerprint"])) != expected:
                raise InputError("survey", "files", f"lift chunk {k + 1}/{n_chunks} claimed on other inputs: the "
                                 "survey's mesh, labels, cameras or detection set changed while the job ran; submit it again")
            shape = tuple(int(v) for v in z["shape"])
            claims = sparse.csr_matrix((np.ones(len(z["indices"]), dtype=np.float32), z["indices"], z["indptr"]),
                                       shape=shape)
            out.append((z["rows"], claims))
    return out
