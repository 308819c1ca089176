"""Content-addressed file store: blobs named by the sha256 of their bytes, stored once, read-only.

Writers stream into a `TempBlob` (a temporary file that hashes while it is written, keeping the
original suffix so loaders can dispatch on the extension), then `commit` moves it into place.
`FileStore` is the small interface; `LocalFileStore` keeps blobs on local disk. An S3-compatible store
implements the same methods (`local_path` would download to a cache; `materialize` the same).
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import re
import shutil
import stat
import tempfile
import uuid
from pathlib import Path
from typing import BinaryIO, Iterator, Protocol

CHUNK = 1 << 20


def without_paths_under(text: str, root: Path | str) -> str:
    """`text` with each path inside `root` (the file store: blobs, temporaries, job scratch folders) replaced by
    its last component, the file's own name: messages users see never show the server's layout."""
    return re.sub(re.escape(str(root)) + r"[^\s'\":,;()\[\]]*", lambda m: m.group(0).rstrip("/").rsplit("/", 1)[-1],
                  text)


class TooLarge(Exception):
    """The upload went past the configured size limit."""

    def __init__(self, limit: int):
        self.limit = limit
        super().__init__(f"upload exceeds the limit of {limit} bytes")


class TempBlob:
    """A temporary file being written: hashes and counts the bytes as they come."""

    def __init__(self, path: Path, original_name: str, limit: int | None = None):
        self.path = path
        self.original_name = original_name
        self.limit = limit
        self.size = 0
        self._hash = hashlib.sha256()
        self._fh: BinaryIO | None = open(path, "wb")
        self._sha: str | None = None

    def write(self, data: bytes | memoryview) -> None:
        n = len(data)
        if self.limit is not None and self.size + n > self.limit:
            raise TooLarge(self.limit)
        self.size += n
        self._hash.update(data)
        self._fh.write(data)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
            self._sha = self._hash.hexdigest()

    @property
    def sha256(self) -> str:
        if self._sha is None:
            self.close()
        return self._sha  # type: ignore[return-value]

    def discard(self) -> None:
        self.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


class FileStore(Protocol):
    def new_temp(self, original_name: str, limit: int | None = None) -> TempBlob: ...
    def commit(self, temp: TempBlob) -> str: ...
    def put_file(self, path: Path, original_name: str | None = None) -> tuple[str, int]: ...
    def exists(self, sha256: str) -> bool: ...
    def open(self, sha256: str) -> BinaryIO: ...
    def local_path(self, sha256: str) -> Path: ...
    def materialize(self, sha256: str, suffix: str = "") -> contextlib.AbstractContextManager[Path]: ...
    def delete(self, sha256: str) -> None: ...
    def ping(self) -> bool: ...


def _suffix(name: str) -> str:
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    suffixes = Path(base).suffixes[-2:]
    suf = "".join(suffixes)
    return suf if len(suf) <= 16 and all(c.isalnum() or c in "._-" for c in suf) else ""


class LocalFileStore:
    """Blobs at `root/blobs/ab/cd/<sha256>` (mode 0444); temporary files under `root/tmp/`."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()
        self.blobs = self.root / "blobs"
        self.tmp = self.root / "tmp"
        self.blobs.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)

    # -- writing ------------------------------------------------------------------------------------
    def new_temp(self, original_name: str, limit: int | None = None) -> TempBlob:
        path = self.tmp / f"{uuid.uuid4().hex}{_suffix(original_name)}"
        return TempBlob(path, original_name, limit)

    def new_temp_dir(self) -> Path:
        return Path(tempfile.mkdtemp(dir=self.tmp))

    def commit(self, temp: TempBlob) -> str:
        """Move the finished temporary file into place (read-only); identical content is kept once."""
        sha = temp.sha256
        dest = self.local_path(sha)
        if dest.exists():
            temp.discard()
            return sha
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.chmod(temp.path, stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
        os.replace(temp.path, dest)
        return sha

    def put_file(self, path: Path, original_name: str | None = None) -> tuple[str, int]:
        """Copy a local file into the store, streaming. Returns (sha256, size)."""
        temp = self.new_temp(original_name or Path(path).name)
        try:
            with open(path, "rb") as fh:
                while chunk := fh.read(CHUNK):
                    temp.write(chunk)
            temp.close()
            return self.commit(temp), temp.size
        except BaseException:
            temp.discard()
            raise

    # -- reading ------------------------------------------------------------------------------------
    def local_path(self, sha256: str) -> Path:
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise ValueError("not a sha256 hex digest")
        return self.blobs / sha256[:2] / sha256[2:4] / sha256

    def exists(self, sha256: str) -> bool:
        return self.local_path(sha256).is_file()

    def open(self, sha256: str) -> BinaryIO:
        return open(self.local_path(sha256), "rb")

    @contextlib.contextmanager
    def materialize(self, sha256: str, suffix: str = "") -> Iterator[Path]:
        """A path to the blob's bytes ending in `suffix` (a hard link in tmp, else a copy), removed after."""
        src = self.local_path(sha256)
        dest = self.tmp / f"{uuid.uuid4().hex}{suffix}"
        try:
            try:
                os.link(src, dest)
            except OSError:
                shutil.copyfile(src, dest)
            yield dest
        finally:
            with contextlib.suppress(FileNotFoundError):
                dest.unlink()

    def delete(self, sha256: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.local_path(sha256).unlink()

    @contextlib.contextmanager
    def guard(self, *, collect: bool = False) -> Iterator[None]:
        """Blob collection against writers, across threads and processes (an flock on `root/.blobs.lock`).

        A writer holds it shared from `commit` until the database row that names the blob is committed; the
        collector (`collect=True`) holds it exclusively while it checks that no row names a blob and removes it.
        So a blob is never removed between its commit and the commit of a row naming it (issue 26 row 2)."""
        with open(self.root / ".blobs.lock", "a+b") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX if collect else fcntl.LOCK_SH)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def ping(self) -> bool:
        probe = self.tmp / f".ping-{uuid.uuid4().hex}"
        try:
            probe.write_bytes(b"")
            probe.unlink()
            return self.blobs.is_dir()
        except OSError:
            return False
