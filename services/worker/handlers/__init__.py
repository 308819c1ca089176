"""One handler per job kind: handler(ctx, job, scratch) runs the job and writes its results through
services.worker.results.finish_job (or returns "fanout" when chunk tasks will finish it)."""
from __future__ import annotations

from services.worker.handlers.compare import run_compare
from services.worker.handlers.detect import run_detect
from services.worker.handlers.evaluate import run_evaluate
from services.worker.handlers.fpointnet import run_fpointnet
from services.worker.handlers.pipeline import run_pipeline_job
from services.worker.handlers.probe import run_probe
from services.worker.handlers.train_detector import run_train_detector
from services.worker.handlers.train_fpointnet import run_train_fpointnet

HANDLERS = {
    "probe": run_probe,
    "pipeline": run_pipeline_job,
    "evaluate": run_evaluate,
    "detect": run_detect,
    "train_detector": run_train_detector,
    "train_fpointnet": run_train_fpointnet,
    "fpointnet": run_fpointnet,
    "compare": run_compare,
}
