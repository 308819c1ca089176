"""reeflift's web page: static files served by the API itself at `/` (three.js from the npm registry, installed by
`make install` into services/web/node_modules; no CDN). The page talks only to `/api/v1`, with the user's key."""
from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles

HERE = Path(__file__).resolve().parent
STATIC = HERE / "static"
THREE = HERE / "node_modules" / "three"


def mount_web(app: FastAPI) -> None:
    app.mount("/static", StaticFiles(directory=STATIC), name="web-static")
    if THREE.is_dir():
        app.mount("/vendor/three", StaticFiles(directory=THREE), name="web-three")
    else:
        @app.get("/vendor/three/{path:path}", include_in_schema=False)
        def _no_three(path: str):
            return PlainTextResponse("three.js is not installed: run `make install` (npm ci in services/web)",
                                     status_code=404)

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})
