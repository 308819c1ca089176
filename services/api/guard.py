"""`Guard`, the API's outermost ASGI middleware: what must hold before any route runs (issue 26 rows 4 and 12).

- A request that may carry a body (anything but GET/HEAD/OPTIONS) under /api/v1 is authenticated from its headers
  before a byte of the body is read: without a valid key it answers 401 and the connection closes, so a body sent
  without a key costs no memory. The principal found is handed to the route's `current_key` (no second lookup).
- A body that is not multipart/form-data (JSON) is limited to `Settings.max_json_bytes`: a larger Content-Length
  answers 413 before reading; a body without a length is counted as it comes and answers 413 at the limit.
  (Multipart uploads stream to disk under `max_upload_bytes`: services/api/uploading.py.)
- Every response carries `X-Content-Type-Options: nosniff`, `X-Frame-Options: DENY`, `Referrer-Policy:
  no-referrer` and a Content-Security-Policy: the page's own (self only; its inline import map allowed by
  hash), the API docs' (self plus the inline scripts Swagger UI and ReDoc start with), `default-src 'none'` for
  everything else (JSON, files).
- HEAD is answered as GET without the body.
"""
from __future__ import annotations

import base64
import hashlib
import json
import re
from pathlib import Path

from fastapi import HTTPException
from fastapi.security import HTTPAuthorizationCredentials
from starlette.requests import Request
from services.api.deps import current_key

BODY_METHODS_EXEMPT = {"GET", "HEAD", "OPTIONS"}
PRINCIPAL_SCOPE_KEY = "reeflift.principal"
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data:; worker-src 'self' blob:; frame-ancestors 'none'; base-uri 'self'; form-action 'self'")
API_CSP = "default-src 'none'; frame-ancestors 'none'"


def page_csp(index_html: Path) -> str:
    """The page's policy: scripts, styles, data and connections from the page's own origin only; images also
    from blob: (the page turns authenticated downloads into blob URLs) and data: (its empty favicon). Inline
    scripts of index.html (the import map) are allowed by their sha256, read from the file itself."""
    text = index_html.read_text(encoding="utf-8") if index_html.is_file() else ""
    hashes = ["'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
              for body in re.findall(r"<script(?![^>]*\bsrc=)[^>]*>(.*?)</script>", text, flags=re.S)]
    return ("default-src 'self'; script-src 'self' " + " ".join(hashes) + "; style-src 'self'; "
            "img-src 'self' blob: data:; connect-src 'self'; object-src 'none'; frame-ancestors 'none'; "
            "base-uri 'self'; form-action 'self'").replace("  ", " ")


async def _reply(send, status: int, detail, headers: tuple = ()) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"), *headers]})
    await send({"type": "http.response.body", "body": body})


def _too_large(limit: int) -> dict:
    return {"file": "body", "element": "size", "problem": f"JSON body larger than the limit of {limit} bytes"}


class Guard:
    def __init__(self, app, api_prefix: str, max_json_bytes: int, index_html: Path):
        self.app = app
        self.prefix = api_prefix.rstrip("/") + "/"
        self.limit = max_json_bytes
        self.page_csp = page_csp(index_html).encode()

    def _csp(self, path: str) -> bytes:
        if path == "/" or path.startswith(("/static/", "/vendor/")):
            return self.page_csp
        if path.startswith(("/docs", "/redoc")):
            return DOCS_CSP.encode()
        return API_CSP.encode()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        head = scope["method"] == "HEAD"
        if head:
            scope = {**scope, "method": "GET"}
        extra = [(b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
                 (b"referrer-policy", b"no-referrer"), (b"content-security-policy", self._csp(scope["path"]))]

        async def guarded_send(message):
            if message["type"] == "http.response.start":
                names = {k.lower() for k, _ in message.get("headers", ())}
                message = {**message, "headers": [*message.get("headers", ()),
                                                  *(h for h in extra if h[0] not in names)]}
            elif head and message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        if scope["method"] in BODY_METHODS_EXEMPT or not scope["path"].startswith(self.prefix):
            return await self.app(scope, receive, guarded_send)
        try:
            scope.setdefault("state", {})
            principal = await self._authenticate(scope)
        except HTTPException as exc:
            hdrs = tuple((k.lower().encode(), v.encode()) for k, v in (exc.headers or {}).items())
            return await _reply(guarded_send, exc.status_code, exc.detail, hdrs)
        scope[PRINCIPAL_SCOPE_KEY] = principal
        headers = dict(scope["headers"])
        ctype = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
        if ctype == b"multipart/form-data":
            return await self.app(scope, receive, guarded_send)
        length = headers.get(b"content-length", b"")
        if length.isdigit() and int(length) > self.limit:
            return await _reply(guarded_send, 413, _too_large(self.limit))
        chunks: list[bytes] = []
        total = 0
        while True:  # at most `limit` bytes are held: JSON bodies are small
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            total += len(message.get("body", b""))
            if total > self.limit:
                return await _reply(guarded_send, 413, _too_large(self.limit))
            chunks.append(message.get("body", b""))
            if not message.get("more_body"):
                break
        replay = {"type": "http.request", "body": b"".join(chunks), "more_body": False}

        async def replayed():
            nonlocal replay
            if replay is not None:
                m, replay = replay, None
                return m
            return await receive()

        return await self.app(scope, replayed, guarded_send)

    async def _authenticate(self, scope):
        raw = dict(scope["headers"]).get(b"authorization", b"").decode("latin-1")
        scheme, _, token = raw.partition(" ")
        creds = HTTPAuthorizationCredentials(scheme=scheme, credentials=token.strip()) if raw else None
        return await current_key(Request(scope), creds)
