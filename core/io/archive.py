"""Bounded reads of user archives (zip, tar of any compression): member names checked, expansion capped.

Every refusal is an `InputError` naming the archive (as the user called it), the member and the problem;
one that would expand past its limit is an `ExpansionLimit` (the API's 413). Nothing is extracted before
the names, kinds and declared sizes of the members are checked, and what really comes out of a member is
counted too (a zip may declare less than it holds).
"""
from __future__ import annotations

import re
import stat
import tarfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any

from core.errors import ExpansionLimit, InputError

# Photographs barely compress (a zip or tar.gz of JPEGs is about 1:1), a zip bomb expands a thousandfold:
# what an archive's members may expand to is at most this many times the archive's size.
MAX_EXPANSION_RATIO = 50
COLMAP_MODEL_FILES = ("cameras", "images")  # each .txt or .bin; points3D is not needed and not extracted
MAX_MODEL_BYTES = 4 << 30  # a COLMAP cameras+images pair far beyond any survey's: a decompression bomb
_JUNK = re.compile(r"(^|/)(__MACOSX/|\.DS_Store$|Thumbs\.db$|\._)")
_CHUNK = 1 << 20


def is_junk(name: str) -> bool:
    """An operating system's litter (`__MACOSX/`, `.DS_Store`, `Thumbs.db`, `._*`), never the user's data."""
    return _JUNK.search(name) is not None


@dataclass
class ArchiveEntry:
    name: str  # the member's checked path (callers may keep a shorter name, such as an image's base name)
    member: Any  # ZipInfo or TarInfo
    size: int  # declared bytes


@dataclass
class Archive:
    """An open zip or tar: `entries` its regular files (or those a caller kept), `skipped` what it set aside."""

    kind: str  # "zip" or "tar"
    handle: Any  # zipfile.ZipFile or tarfile.TarFile
    entries: list[ArchiveEntry] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def open(self, entry: ArchiveEntry) -> IO[bytes]:
        if self.kind == "zip":
            return self.handle.open(entry.member)
        return self.handle.extractfile(entry.member)

    def close(self) -> None:
        self.handle.close()

    def __enter__(self) -> Archive:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def is_archive(path: Path) -> bool:
    """A zip or a tar (any compression) by content."""
    if zipfile.is_zipfile(path):
        return True
    try:
        return tarfile.is_tarfile(path)
    except (OSError, ValueError):
        return False


def ratio_limit(archive_size: int) -> int:
    """MAX_EXPANSION_RATIO times the archive's size in bytes (at least that times one byte)."""
    return MAX_EXPANSION_RATIO * max(archive_size, 1)


def expansion_cap(archive_size: int, max_bytes: int) -> int:
    """What an archive of `archive_size` bytes may expand to, in bytes: `max_bytes` or ratio_limit, the less."""
    return min(max_bytes, ratio_limit(archive_size))


def too_expanded(archive_name: str, element: str, limit: int, why: str) -> ExpansionLimit:
    return ExpansionLimit(archive_name, element, f"the archive expands past {limit} bytes ({why})")


def check_member_name(archive_name: str, raw: str) -> str:
    """The member's path with `/` separators; refuses absolute paths, '..' and NUL."""
    name = raw.replace("\\", "/")
    if name.startswith("/") or re.match(r"^[A-Za-z]:", name):
        raise InputError(archive_name, raw, "absolute path in archive")
    if ".." in PurePosixPath(name).parts:
        raise InputError(archive_name, raw, "path with '..' in archive")
    if "\x00" in name:
        raise InputError(archive_name, raw, "NUL in archive entry name")
    return name


def open_archive(path: Path, archive_name: str) -> Archive:
    """Open a zip or tar (any compression) at `path`, called `archive_name` in errors: an Archive whose
    entries are its regular files. Refuses absolute paths, '..', NUL, links and special files before
    anything is extracted, and a tar whose declared sizes pass ratio_limit as soon as its headers say so."""
    if zipfile.is_zipfile(path):
        try:
            zf = zipfile.ZipFile(path)
            infos = zf.infolist()
        except (zipfile.BadZipFile, OSError, ValueError) as exc:
            raise InputError(archive_name, "archive", f"not a readable zip: {exc}") from exc
        arc = Archive("zip", zf)
        try:
            arc.entries = _zip_entries(infos, archive_name)
        except BaseException:
            arc.close()
            raise
        return arc
    try:
        tf = tarfile.open(path, "r:*")
    except (tarfile.TarError, OSError, EOFError, ValueError) as exc:
        raise InputError(archive_name, "archive", f"not a zip or tar archive: {exc}") from exc
    arc = Archive("tar", tf)
    try:
        arc.entries = _tar_entries(_tar_members(tf, archive_name, ratio_limit(path.stat().st_size)), archive_name)
    except BaseException:
        arc.close()
        raise
    return arc


def _zip_entries(infos: list[zipfile.ZipInfo], archive_name: str) -> list[ArchiveEntry]:
    out = []
    for info in infos:
        name = check_member_name(archive_name, info.filename)
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode):
            raise InputError(archive_name, info.filename, "symbolic link in archive")
        if info.is_dir():
            continue
        if stat.S_IFMT(mode) and not stat.S_ISREG(mode):
            raise InputError(archive_name, info.filename, "special file in archive")
        out.append(ArchiveEntry(name, info, info.file_size))
    return out


def _tar_entries(members: list[tarfile.TarInfo], archive_name: str) -> list[ArchiveEntry]:
    out = []
    for m in members:
        name = check_member_name(archive_name, m.name)
        if m.issym() or m.islnk():
            raise InputError(archive_name, m.name, "link in archive")
        if m.isdir():
            continue
        if not m.isfile():
            raise InputError(archive_name, m.name, "special file in archive")
        out.append(ArchiveEntry(name, m, m.size))
    return out


def _tar_members(tf: tarfile.TarFile, archive_name: str, limit: int) -> list[tarfile.TarInfo]:
    # A tar is read member by member (reaching a member's header means decompressing everything before it): the
    # declared sizes are summed as the headers come, so a bomb stops at its first huge member, not after
    # decompressing the whole stream as getmembers() would.
    members, declared = [], 0
    try:
        for m in tf:
            declared += m.size
            if declared > limit:
                raise too_expanded(archive_name, m.name, limit, f"{declared} bytes declared by the first "
                                   f"{len(members) + 1} members; limit: {MAX_EXPANSION_RATIO} times the archive's size")
            members.append(m)
    except InputError:  # a ValueError too: not to be taken for a broken stream
        raise
    except (tarfile.TarError, OSError, EOFError, ValueError) as exc:
        raise InputError(archive_name, "archive", f"not a zip or tar archive: {exc}") from exc
    return members


def expansion_limit(arc: Archive, archive_name: str, archive_size: int, max_bytes: int) -> int:
    """The bytes the archive's entries may expand to: `max_bytes` and MAX_EXPANSION_RATIO times the
    archive's size. Declared sizes over it are refused (ExpansionLimit) before anything is extracted."""
    by_ratio = ratio_limit(archive_size)
    limit = min(max_bytes, by_ratio)
    why = (f"the upload limit of {max_bytes} bytes" if max_bytes <= by_ratio
           else f"{MAX_EXPANSION_RATIO} times the archive's {archive_size} bytes")
    declared = sum(e.size for e in arc.entries)
    if declared > limit:
        raise too_expanded(archive_name, "archive", limit, f"{declared} bytes declared; limit: {why}")
    return limit


def extract_entry(arc: Archive, entry: ArchiveEntry, archive_name: str, out, budget: int, limit: int,
                  overflow: InputError | None = None) -> int:
    """Copy one entry into `out` (anything with `write`), counting what really comes out. Returns the bytes
    written; past `budget` (what is left of `limit`) raises `overflow`, by default an ExpansionLimit."""
    written = 0
    try:
        with arc.open(entry) as fh:
            while chunk := fh.read(_CHUNK):
                written += len(chunk)
                if written > budget:
                    raise overflow or too_expanded(archive_name, entry.name, limit, "counted while extracting")
                out.write(chunk)
    except InputError:
        raise
    except Exception as exc:  # a corrupt member: the archive's problem, named
        raise InputError(archive_name, entry.name, f"could not extract: {exc}"[:300]) from exc
    return written


def read_zip_member(z: zipfile.ZipFile, info: zipfile.ZipInfo, source, max_bytes: int | None, what: str) -> bytes:
    """A zip member's bytes, refused (ExpansionLimit naming `source` and the member) when declared or found
    larger than `max_bytes` (None: no limit). `what` says what the member is, for the message."""
    if max_bytes is None:
        return z.read(info)
    if info.file_size > max_bytes:
        raise ExpansionLimit(source, info.filename, f"{what} declares {info.file_size} bytes, over the "
                             f"{max_bytes} bytes it may expand to")
    out = bytearray()
    with z.open(info) as fh:
        while block := fh.read(_CHUNK):
            out += block
            if len(out) > max_bytes:  # a member may hold more than it declares
                raise ExpansionLimit(source, info.filename, f"{what} expands past {max_bytes} bytes")
    return bytes(out)


# ------------------------------------------------------------------------------------------- COLMAP
def _colmap_model_dir(archive_name: str, names: list[str]) -> tuple[str, str]:
    """(folder inside the archive, extension) of the one COLMAP model: cameras.X + images.X side by side."""
    found: dict[tuple[str, str], set[str]] = {}
    for n in names:
        if is_junk(n):
            continue
        folder, _, base = n.rpartition("/")
        stem, _, ext = base.rpartition(".")
        if stem in COLMAP_MODEL_FILES and ext in ("txt", "bin"):
            found.setdefault((folder, ext), set()).add(stem)
    models = sorted(k for k, v in found.items() if v == set(COLMAP_MODEL_FILES))
    if not models:
        partial = sorted(f"{f + '/' if f else ''}{s}.{e}" for (f, e), v in found.items() for s in v)
        raise InputError(archive_name, "archive",
                         "no COLMAP model: the archive needs cameras.txt + images.txt (or cameras.bin + "
                         "images.bin) at its root or under sparse/0/" + (f"; found only {', '.join(partial)}"
                                                                         if partial else ""))
    if len(models) > 1:
        preferred = [m for m in models if m[0] in ("", "sparse/0")]
        if len(preferred) != 1:
            shown = ", ".join(f"{f or '(root)'} ({e})" for f, e in models)
            raise InputError(archive_name, "archive", f"several COLMAP models in the archive: {shown}; send one")
        models = preferred
    return models[0]


def extract_colmap_archive(path: Path, archive_name: str, dest: Path) -> Path:
    """Extract the COLMAP model (cameras + images, .txt or .bin) of a zip/tar into `dest` (created) with the
    checks of open_archive; returns `dest`, a folder `core.io.cameras.load_cameras` reads.
    The model may lie at the archive's root, under sparse/0/, or in any one folder."""
    return extract_colmap_model(path, archive_name, dest)[0]


def extract_colmap_model(path: Path, archive_name: str, dest: Path) -> tuple[Path, dict[str, str]]:
    """extract_colmap_archive, also returning {extracted file name: the archive member it came from}."""
    with open_archive(path, archive_name) as arc:
        folder, ext = _colmap_model_dir(archive_name, [e.name for e in arc.entries])
        wanted = {f"{folder + '/' if folder else ''}{stem}.{ext}": stem for stem in COLMAP_MODEL_FILES}
        picked = [e for e in arc.entries if e.name in wanted]
        cap = min(MAX_MODEL_BYTES, ratio_limit(path.stat().st_size))
        if sum(e.size for e in picked) > cap:
            raise too_expanded(archive_name, "archive", cap, "declared sizes of the COLMAP model")
        dest.mkdir(parents=True, exist_ok=True)
        for e in picked:
            # a member may not pass its own declared size either: the declared sum is what was checked
            larger = InputError(archive_name, e.name, "member larger than its declared size")
            with open(dest / f"{wanted[e.name]}.{ext}", "wb") as out:
                extract_entry(arc, e, archive_name, out, min(max(e.size, 0), cap), cap, overflow=larger)
        return dest, {f"{stem}.{ext}": n for n, stem in wanted.items()}
