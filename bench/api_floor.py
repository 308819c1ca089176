"""The reference for bench/api.py's GET latency: a bare FastAPI app on the same uvicorn, one `async def` route that
returns a small response model (a site's six fields) with no middleware, no authentication and no database. What
a GET costs here is the framework's floor on this machine; what reeflift's GETs cost above it is ours.

    uvicorn --app-dir bench api_floor:app
"""
from __future__ import annotations

from datetime import datetime, timezone

from fastapi import FastAPI
from pydantic import BaseModel


class SiteLike(BaseModel):
    id: int
    name: str
    region: str | None
    latitude: float | None
    longitude: float | None
    created_at: datetime


app = FastAPI()
_SITE = dict(id=1, name="Looe Key", region="Florida Keys", latitude=24.546, longitude=-81.406,
             created_at=datetime(2024, 5, 1, 12, tzinfo=timezone.utc))


@app.get("/ping", response_model=SiteLike)
async def ping() -> SiteLike:
    return SiteLike(**_SITE)


@app.get("/health")
async def health() -> dict:
    return {"status": "ok"}
