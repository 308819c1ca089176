"""Issue 26 row 8: a small tar.gz whose one member declares 2 GiB is refused (413) as soon as that member's
header is read, within about a second of the API's CPU, not after decompressing the whole stream."""
from __future__ import annotations

import io
import os
import tarfile
import zlib
from pathlib import Path

BLOCK = 64 << 20


def _gzip(data: bytes) -> bytes:
    c = zlib.compressobj(9, zlib.DEFLATED, 31)  # one gzip member
    return c.compress(data) + c.flush()


def bomb(blocks: int = 32) -> bytes:
    """A tar.gz of one `blocks * 64 MiB` member of zeros, ~2 MB compressed: gzip members concatenated (every
    64 MiB block of zeros after the first is the same member), the tar header in the first."""
    info = tarfile.TarInfo("P1_0001.jpg")
    info.size = blocks * BLOCK - 512 - 1024  # the data, then the two zero blocks that end the archive
    header = info.tobuf(format=tarfile.USTAR_FORMAT)
    zeros = _gzip(bytes(BLOCK))
    return _gzip(header + bytes(BLOCK - len(header))) + zeros * (blocks - 1)


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_row08_tar_bomb_refused_fast(sqlite_api):
    body = bomb()
    assert len(body) < 4 << 20
    with tarfile.open(fileobj=io.BytesIO(body[:1 << 16]), mode="r|gz") as tf:  # it is what it claims to be
        assert next(iter(tf)).size > 1 << 30
    sid = sqlite_api.survey()
    pid = sqlite_api.stack.procs[0].pid
    cpu0 = _cpu_seconds(pid)
    r = sqlite_api.http.post(f"/surveys/{sid}/images", files={"archive": ("bomb.tar.gz", body)})
    cpu = _cpu_seconds(pid) - cpu0
    assert r.status_code == 413, r.text
    assert r.json()["detail"]["file"] == "bomb.tar.gz"
    assert cpu < 1.0, f"{cpu:.2f} s of CPU"
    assert sqlite_api.http.get(f"/surveys/{sid}/files").json() == {"items": [], "next_cursor": None}
