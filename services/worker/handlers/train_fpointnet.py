"""`train_fpointnet`: train Frustum PointNet on the survey's truth; stores `fpointnet_checkpoint`."""
from __future__ import annotations

from pathlib import Path

from core.errors import InputError
from services.job_params import TrainFpointnetParams
from services.store.models import Job
from services.worker.common import materialize, store_checkpoint
from services.worker.kind_handlers import handles
from services.worker.progress import JobContext


@handles("train_fpointnet")
def run_train_fpointnet(ctx: JobContext, job: Job, params: TrainFpointnetParams, scratch: Path) -> None:
    try:
        from core.fpointnet.train import train_fpointnet  # type: ignore[import-not-found]
    except ImportError as exc:
        raise InputError("kind", "train_fpointnet", f"core.fpointnet.train is not available: {exc}") from exc
    _, survey = materialize(ctx, job, scratch)
    out = scratch / "fpointnet.pt"
    p = ctx.stage("train_fpointnet", 0.05, 0.95)
    train_fpointnet(survey, out=out, **params.config, progress=p,
                    should_cancel=ctx.should_cancel)
    store_checkpoint(ctx, job, out, "fpointnet_checkpoint")
