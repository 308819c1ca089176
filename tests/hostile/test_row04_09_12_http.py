"""Issue 26 rows 4, 9 and 12, against a real uvicorn process: authentication before the body is read, JSON bodies
limited before reading, multipart text fields bounded; a lone surrogate answers 422; the page and the API carry
CSP, frame, sniffing and referrer headers, and HEAD works."""
from __future__ import annotations

import socket
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx


def _raw(url: str, head: bytes, body: bytes = b"", timeout: float = 10) -> bytes:
    """Send request headers (+ the start of a body) and read the answer without sending the rest."""
    u = urlsplit(url)
    with socket.create_connection((u.hostname, u.port), timeout=timeout) as s:
        s.sendall(head + body)
        out = b""
        t0 = time.monotonic()
        while b"\r\n\r\n" not in out and time.monotonic() - t0 < timeout:
            chunk = s.recv(65536)
            if not chunk:
                break
            out += chunk
        return out


def _rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def test_row04_auth_and_size_before_the_body(sqlite_api):
    url, key = sqlite_api.stack.url, sqlite_api.stack.key
    big = 300 * 1024 * 1024
    # no key, a 300 MB body announced: 401 comes back with only 1 KiB of it sent
    t0 = time.monotonic()
    answer = _raw(url, f"POST /api/v1/sites HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                       f"Content-Length: {big}\r\n\r\n".encode(), b"{" + b" " * 1023)
    assert answer.startswith(b"HTTP/1.1 401"), answer[:200]
    assert time.monotonic() - t0 < 5
    # a key, the same body: 413 before reading (the JSON limit, 1 MiB by default)
    answer = _raw(url, f"POST /api/v1/sites HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\n"
                       f"Content-Type: application/json\r\nContent-Length: {big}\r\n\r\n".encode(), b"{")
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    # no length (chunked): counted as it comes, 413 at the limit, the process does not keep it
    api_pid = sqlite_api.stack.procs[0].pid
    before = _rss(api_pid)

    def chunks():
        yield b'{"name": "'
        for _ in range(64):
            yield b"a" * (1 << 20)

    with httpx.Client(timeout=30) as c:
        try:
            r = c.post(url + "/api/v1/sites", content=chunks(), headers={"Authorization": f"Bearer {key}",
                                                                          "Content-Type": "application/json"})
            assert r.status_code == 413, r.text
        except httpx.TransportError:
            pass  # the server answered 413 and closed while the client was still sending
    assert _rss(api_pid) - before < 32 * 1024 * 1024
    # multipart text fields are bounded too (413), and a JSON body within the limit still works
    sid = sqlite_api.survey()
    r = sqlite_api.http.put(f"/surveys/{sid}/mesh", data={"chunk": "x" * (2 << 20)},
                            files={"file": ("m.ply", b"ply\n")})
    assert r.status_code == 413, r.text
    assert sqlite_api.http.post("/sites", json={"name": "ok " + "x" * 150}).status_code == 201


def test_row09_lone_surrogate_is_422(sqlite_api):
    for path in ("/sites",):
        r = sqlite_api.http.post(path, content=b'{"name": "x\\ud800y"}', headers={"Content-Type": "application/json"})
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"][-1] == "name"
    sid = sqlite_api.survey()
    r = sqlite_api.http.patch(f"/surveys/{sid}", content=b'{"notes": "\\udfff"}',
                              headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text


def test_row12_security_headers_and_head(sqlite_api):
    url = sqlite_api.stack.url
    page = httpx.get(url + "/")
    assert page.status_code == 200
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp and "http" not in csp
    assert "'unsafe-inline'" not in csp
    for r in (page, sqlite_api.http.get("/sites"), httpx.get(url + "/static/app.js")):
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["x-frame-options"] == "DENY"
        assert r.headers["referrer-policy"] == "no-referrer"
        assert "content-security-policy" in r.headers
    head = httpx.head(url + "/")
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-security-policy"] == csp
