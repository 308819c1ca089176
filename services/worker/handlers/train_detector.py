"""`train_detector`: train a detector on the survey's annotated images; stores `detector_checkpoint`."""
from __future__ import annotations
# Deferred imports: torchvision's detectors load with the first training
# job, so every worker starts light.

import json
from pathlib import Path

from services.job_params import TrainDetectorParams
from services.store.models import Job
from services.worker.common import materialize, store_checkpoint
from services.worker.kind_handlers import handles
from services.worker.progress import JobContext


@handles("train_detector")
def run_train_detector(ctx: JobContext, job: Job, params: TrainDetectorParams, scratch: Path) -> None:
    from core.detection.surveyview import load_image_survey
    from core.detection.train import TrainConfig, train_detector

    m, _ = materialize(ctx, job, scratch, load=False)
    if "split" not in m.files:  # derived split (all test) is useless for training: train on all
        (m.root / "split.json").write_text(json.dumps({"train": sorted(m.images), "test": []}))
    survey = load_image_survey(m.root)
    cfg = TrainConfig.from_dict(params.config)
    out = scratch / "detector.pt"
    p = ctx.stage("train_detector", 0.05, 0.95)
    # device None: CUDA when the worker has it (the `gpu` queue's workers), else the CPU
    train_detector(survey, cfg, out, progress=p, should_cancel=ctx.should_cancel, show_progress_bar=False,
                   log=ctx.log)
    store_checkpoint(ctx, job, out, "detector_checkpoint")
