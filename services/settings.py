"""Service settings, read from the environment (prefix `REEFLIFT_`), with embedded defaults under `./var/`.

    REEFLIFT_DATABASE_URL      sqlite:///./var/reeflift.db   (PostgreSQL in production: postgresql+psycopg2://...)
    REEFLIFT_STORAGE_DIR       ./var/store                   content-addressed blobs + upload temp files
    REEFLIFT_BROKER_URL        sqla+sqlite:///./var/broker.db  Celery broker (redis://... in production)
    REEFLIFT_MAX_UPLOAD_BYTES  4 GiB                         per multipart request body; larger answers 413
    REEFLIFT_MAX_JSON_BYTES    1 MiB                         per JSON (non-multipart) body; larger answers 413
    REEFLIFT_MAX_PAGE_SIZE     1000                          colony list `limit` ceiling
    REEFLIFT_AUTH_CACHE_SECONDS 10                           in-process cache of resolved API keys (0: off)
    REEFLIFT_VIEW_CACHE_BYTES  2 GiB                         the 3D view's decimated meshes on disk (least recently used out)
    REEFLIFT_SERVER_TIMING     0                             1: `Server-Timing: app;dur=MS` (app entry to response start)
    REEFLIFT_API_WORKERS       1                             uvicorn worker processes of `reeflift serve` and the compose API
  worker:
    REEFLIFT_SCRATCH_DIR       <storage dir>/scratch         per-job working folders
    REEFLIFT_JOB_STALE_SECONDS 60                            a running job whose heartbeat is older is re-queued
    REEFLIFT_REAPER            1                             0: this worker runs no reaper thread
    REEFLIFT_DETECT_CHUNK      16                            images per detection task (detection fans out)
    REEFLIFT_LIFT_CHUNK        3000                          detections per lift-claims task: a consensus pipeline
                                                             over a larger set fans its claims out (0: never)
    REEFLIFT_TIME_LIMITS       (per kind, services/worker/app.py)  JSON {kind: [soft s, hard s]} overrides
    REEFLIFT_VISIBILITY_TIMEOUT longest hard limit + 1 h     Redis redelivery timeout of an unacknowledged task
    REEFLIFT_REDIS_PREFIX      (none)                        key prefix of every broker key (shared Redis)
    REEFLIFT_RESULT_BACKEND    (from the broker)             Celery result backend URL
    REEFLIFT_BROKER_POLL       0.25                          seconds between polls of an SQL broker
  client (`reeflift client`, services/client.py):
    REEFLIFT_URL               http://127.0.0.1:8000         the API
    REEFLIFT_API_KEY           (none)                        the key sent as X-API-Key
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="REEFLIFT_", extra="ignore")

    database_url: str = "sqlite:///./var/reeflift.db"
    storage_dir: Path = Path("./var/store")
    broker_url: str = "sqla+sqlite:///./var/broker.db"
    max_upload_bytes: int = 4 * 1024**3
    max_json_bytes: int = 1024**2  # a JSON body larger than this answers 413 before it is read
    max_page_size: int = 1000
    auth_cache_seconds: float = 10.0
    db_pool_size: int = 10
    db_echo: bool = False
    ready_timeout_seconds: float = 2.0
    server_timing: bool = False  # REEFLIFT_SERVER_TIMING=1: a `Server-Timing: app;dur=MS` header on every response
    view_cache_bytes: int = Field(2 * 1024**3, ge=0)
    # Python runs one request at a time per process (the GIL): on a host with cores to spare, more processes serve
    # more requests at once. Each has its own database pools (2 x db_pool_size connections) and key cache.
    api_workers: int = Field(1, ge=1)
    # worker
    scratch_dir: Path | None = None
    job_stale_seconds: float = 60.0
    reaper: bool = True
    detect_chunk: int = Field(16, ge=1)
    # A worker's first lift chunk of a job loads the survey and builds its ray-casting BVH (~1 s on `standard`), and
    # the done task loads it again: below a few thousand detections the claims cost less than that overhead
    # (docs/jobs.md, bench/lift_fanout.py).
    lift_chunk: int = Field(3000, ge=0)
    time_limits: dict[str, tuple[int, int]] = Field(default_factory=dict)
    visibility_timeout: float | None = None
    redis_prefix: str | None = None
    result_backend: str | None = None
    broker_poll: float = 0.25
    # client
    url: str = "http://127.0.0.1:8000"
    api_key: str | None = None

    @field_validator("scratch_dir", "visibility_timeout", "redis_prefix", "result_backend", "api_key", mode="before")
    @classmethod
    def _empty_is_unset(cls, v):
        return None if v == "" else v


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
