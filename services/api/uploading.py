"""Streaming multipart/form-data: each file part goes straight into a hashing temporary file of the store.

Nothing is read whole into memory: the request body is fed in ~1 MiB batches to python-multipart's
parser in a worker thread, which writes file parts to `TempBlob`s (sha256 computed on the way) and
keeps small text fields in memory (MAX_FIELD_BYTES each, MAX_TEXT_BYTES in all: 413 past them). The total body is
capped at `Settings.max_upload_bytes` (413).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import anyio
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from services.store.files import LocalFileStore, TempBlob, TooLarge
from services.store.validation import UploadError

MAX_FIELD_BYTES = 64 * 1024
MAX_TEXT_BYTES = 1 << 20  # all text fields of one body together: they are held in memory, files are not
MAX_PARTS = 100_000
BATCH = 1 << 20


@dataclass
class UploadedPart:
    field: str
    filename: str
    content_type: str | None
    temp: TempBlob


@dataclass
class ParsedForm:
    files: dict[str, list[UploadedPart]] = field(default_factory=dict)
    fields: dict[str, str] = field(default_factory=dict)

    def one(self, name: str, *, required: bool = True) -> UploadedPart | None:
        parts = self.files.get(name, [])
        if not parts:
            if required:
                raise UploadError(name, "form", f"missing multipart file field `{name}`")
            return None
        if len(parts) > 1:
            raise UploadError(name, "form", f"expected one file in field `{name}`, got {len(parts)}")
        return parts[0]

    def all_parts(self) -> list[UploadedPart]:
        return [p for ps in self.files.values() for p in ps]

    def discard(self) -> None:
        for p in self.all_parts():
            p.temp.discard()


class _Collector:
    def __init__(self, store: LocalFileStore):
        self.store = store
        self.form = ParsedForm()
        self._headers: dict[bytes, bytes] = {}
        self._hfield = b""
        self._hvalue = b""
        self._part: UploadedPart | None = None
        self._fname: str | None = None
        self._fbuf: bytearray | None = None
        self._nparts = 0
        self._text_bytes = 0

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.on_part_begin,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
        }

    def on_part_begin(self) -> None:
        self._headers = {}
        self._hfield = b""
        self._hvalue = b""
        self._nparts += 1
        if self._nparts > MAX_PARTS:
            raise UploadError("body", "form", f"more than {MAX_PARTS} parts")

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._hfield += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._hvalue += data[start:end]

    def on_header_end(self) -> None:
        self._headers[self._hfield.lower()] = self._hvalue
        self._hfield = b""
        self._hvalue = b""

    def on_headers_finished(self) -> None:
        disp = self._headers.get(b"content-disposition")
        if disp is None:
            raise UploadError("body", "Content-Disposition", "a multipart part lacks Content-Disposition")
        _, options = parse_options_header(disp)
        name = options.get(b"name", b"").decode("utf-8", "replace")
        if "\x00" in name:
            raise UploadError("body", "Content-Disposition", "NUL in a field name")
        ctype = self._headers.get(b"content-type")
        if b"filename" in options:
            filename = options[b"filename"].decode("utf-8", "replace").replace("\x00", "")
            self._part = UploadedPart(name, filename, ctype.decode("latin-1") if ctype else None,
                                      self.store.new_temp(filename))
            self.form.files.setdefault(name, []).append(self._part)
        else:
            self._fname = name
            self._fbuf = bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._part is not None:
            self._part.temp.write(memoryview(data)[start:end])
        elif self._fbuf is not None:
            self._fbuf += data[start:end]
            self._text_bytes += end - start
            if len(self._fbuf) > MAX_FIELD_BYTES:
                raise UploadError(self._fname or "field", "form", f"text field over {MAX_FIELD_BYTES} bytes",
                                  status=413)
            if self._text_bytes > MAX_TEXT_BYTES:
                raise UploadError(self._fname or "field", "form", f"text fields over {MAX_TEXT_BYTES} bytes in "
                                  "all", status=413)

    def on_part_end(self) -> None:
        if self._part is not None:
            self._part.temp.close()
            self._part = None
        elif self._fbuf is not None:
            self.form.fields[self._fname or ""] = self._fbuf.decode("utf-8", "replace")
            self._fbuf = None
            self._fname = None


async def parse_multipart(request: Request, store: LocalFileStore, limit: int) -> ParsedForm:
    """Parse the request's multipart body into temporary files. Raises TooLarge, UploadError."""
    ctype = request.headers.get("content-type", "")
    kind, params = parse_options_header(ctype)
    if kind != b"multipart/form-data" or not params.get(b"boundary"):
        raise UploadError("body", "Content-Type", "expected multipart/form-data with a boundary", status=415)
    clen = request.headers.get("content-length")
    if clen is not None and clen.isdigit() and int(clen) > limit:
        raise TooLarge(limit)
    collector = _Collector(store)
    try:
        parser = MultipartParser(params[b"boundary"], collector.callbacks())
    except (FormParserError, ValueError) as exc:
        raise UploadError("body", "Content-Type", f"bad multipart boundary: {exc}", status=400) from exc
    total = 0
    buf: list[bytes] = []
    nbuf = 0
    try:
        async for chunk in request.stream():
            if not chunk:
                continue
            total += len(chunk)
            if total > limit:
                raise TooLarge(limit)
            buf.append(chunk)
            nbuf += len(chunk)
            if nbuf >= BATCH:
                data = b"".join(buf)
                buf, nbuf = [], 0
                await anyio.to_thread.run_sync(parser.write, data)
        if buf:
            await anyio.to_thread.run_sync(parser.write, b"".join(buf))
        parser.finalize()
    except ClientDisconnect:
        collector.form.discard()
        raise UploadError("body", "stream", "client disconnected", status=400) from None
    except (FormParserError, ValueError) as exc:
        collector.form.discard()
        raise UploadError("body", "multipart", f"malformed multipart body: {exc}"[:300], status=400) from exc
    except BaseException:
        collector.form.discard()
        raise
    if collector._part is not None:  # body ended inside a part
        collector.form.discard()
        raise UploadError("body", "multipart", "truncated multipart body", status=400)
    return collector.form
