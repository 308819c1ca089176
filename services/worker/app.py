"""The Celery application: `celery -A services.worker.app worker -Q cpu,gpu` (or `reeflift worker`).

Configuration (environment, prefix `REEFLIFT_`; see docs/jobs.md):

    REEFLIFT_BROKER_URL            services.settings.Settings.broker_url (redis://... or sqla+sqlite:///...)
    REEFLIFT_RESULT_BACKEND        only the fan-outs (chords) use results; default: the Redis broker
                                   URL, or db+sqlite:///<broker dir>/results.db for the SQLAlchemy broker
    REEFLIFT_VISIBILITY_TIMEOUT    Redis: seconds before an unacknowledged message is delivered again
                                   (default: the longest hard time limit + 1 h)
    REEFLIFT_TIME_LIMITS           JSON {"kind": [soft, hard], ...} overriding the kinds' declared limits
                                   (services/jobkinds.py)
    REEFLIFT_JOB_STALE_SECONDS     a running job whose heartbeat is older is re-queued by any worker (60; the
                                   reaper looks every third of it, so a lost job is re-queued within 80 s)
    REEFLIFT_REDIS_PREFIX          global key prefix on Redis (tests use a unique one)
    REEFLIFT_DETECT_CHUNK          images per detection chunk task (16)
    REEFLIFT_LIFT_CHUNK            detections per lift-claims chunk task; a larger consensus set fans out (3000; 0: never)
"""
from __future__ import annotations

import os

from celery import Celery
from kombu import Exchange, Queue

from services.jobkinds import KINDS
from services.settings import get_settings


def time_limits() -> dict[str, tuple[int, int]]:
    """Soft / hard time limits (seconds) per job kind: the declared ones (services/jobkinds.py) with the
    settings' overrides (REEFLIFT_TIME_LIMITS)."""
    return {**{name: kind.time_limits for name, kind in KINDS.items()},
            **{k: (int(soft), int(hard)) for k, (soft, hard) in get_settings().time_limits.items()}}


def stale_seconds() -> float:
    return get_settings().job_stale_seconds


def queue_for(kind: str, params: dict | None = None) -> str:
    """The kind's queue rule (services/jobkinds.py) over the job's stored params: training and detection, and
    pipelines and evaluations that run a detector, go to `gpu`. An unknown kind goes to `cpu`, whose worker
    fails the job saying so."""
    spec = KINDS.get(kind)
    return "cpu" if spec is None else spec.queue_for(params)


def enqueue(job_id: int, kind: str, params: dict | None = None) -> None:
    """Send `run_job` (services/worker/tasks.py, by its name) to the kind's queue with the kind's time limits."""
    soft, hard = time_limits().get(kind, time_limits()["pipeline"])
    queue = queue_for(kind, params)
    app.send_task("reeflift.run_job", args=[job_id], queue=queue, routing_key=queue,
                  soft_time_limit=soft, time_limit=hard)


def result_backend(broker: str) -> str:
    explicit = get_settings().result_backend
    if explicit:
        return explicit
    if broker.startswith(("redis://", "rediss://")):
        return broker
    if broker.startswith("sqla+"):
        url = broker[len("sqla+"):]
        if url.startswith("sqlite:///"):
            path = url[len("sqlite:///"):]
            d = os.path.dirname(path) or "."
            return f"db+sqlite:///{os.path.join(d, 'results.db')}"
        return "db+" + url
    return "cache+memory://"


def make_celery() -> Celery:
    settings = get_settings()
    broker = settings.broker_url
    if broker.startswith("sqla+sqlite:///"):
        path = broker[len("sqla+sqlite:///"):]
        if path and path != ":memory:":
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    limits = time_limits()
    longest_hard = max(h for _, h in limits.values())
    visibility = int(settings.visibility_timeout or longest_hard + 3600)
    transport_options: dict = {}
    if broker.startswith(("redis://", "rediss://")):
        transport_options["visibility_timeout"] = visibility
        if settings.redis_prefix:
            transport_options["global_keyprefix"] = settings.redis_prefix
    elif broker.startswith("sqla+"):
        # kombu hands every transport option of this transport to create_engine(), so the poll interval
        # (1 s by default: up to 1 s queue latency) is set on the transport class instead.
        from kombu.transport import sqlalchemy as kombu_sqla

        kombu_sqla.Transport.polling_interval = settings.broker_poll
    app = Celery("reeflift", broker=broker, backend=result_backend(broker), include=["services.worker.tasks"])
    app.conf.update(
        task_serializer="json",
        accept_content=["json"],
        result_serializer="json",
        # Redelivery instead of loss: acknowledge after the task ran; a pool process killed mid-task
        # (SIGKILL, OOM) rejects the message back onto the queue. Tasks are idempotent (tasks.py).
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        # One message at a time per pool process: long jobs must not sit reserved behind another.
        worker_prefetch_multiplier=1,
        worker_max_tasks_per_child=50,
        broker_transport_options=transport_options,
        result_backend_transport_options=dict(transport_options) if "visibility_timeout" in transport_options else {},
        broker_connection_retry_on_startup=True,
        task_ignore_result=True,
        result_expires=24 * 3600,
        task_default_queue="cpu",
        task_queues=(Queue("cpu", Exchange("cpu"), routing_key="cpu"),
                     Queue("gpu", Exchange("gpu"), routing_key="gpu")),
        task_routes={"reeflift.detect_chunk": {"queue": "gpu"}},
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        task_track_started=False,
        worker_cancel_long_running_tasks_on_connection_loss=True,
    )
    app.conf.reeflift_visibility_timeout = visibility
    return app


app = make_celery()
celery_app = app
