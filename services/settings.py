"""Service settings, read from the environment (prefix `REEFLIFT_`), with embedded defaults under `./var/`.

    REEFLIFT_DATABASE_URL      sqlite:///./var/reeflift.db   (PostgreSQL in production: postgresql+psycopg2://...)
    REEFLIFT_STORAGE_DIR       ./var/store                   content-addressed blobs + upload temp files
    REEFLIFT_BROKER_URL        sqla+sqlite:///./var/broker.db  Celery broker (redis://... in production)
    REEFLIFT_MAX_UPLOAD_BYTES  4 GiB                         per multipart request body; larger answers 413
    REEFLIFT_MAX_JSON_BYTES    1 MiB                         per JSON (non-multipart) body; larger answers 413
    REEFLIFT_MAX_PAGE_SIZE     1000                          colony list `limit` ceiling
    REEFLIFT_AUTH_CACHE_SECONDS 10                           in-process cache of resolved API keys (0: off)
    REEFLIFT_SERVER_TIMING     0                             1: `Server-Timing: app;dur=MS` (app entry to response start)
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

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


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
