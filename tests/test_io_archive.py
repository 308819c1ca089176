"""core/io/archive.py: the bounded reads every user archive goes through (image uploads, COLMAP model
archives, Metashape .psz members): good archives round-trip, bombs, traversal and oversize members are
refused naming the archive, the member and the problem."""
from __future__ import annotations

import gzip
import io
import tarfile
import zipfile

import pytest

from core.errors import ExpansionLimit, InputError
from core.io.archive import (MAX_EXPANSION_RATIO, expansion_limit, extract_colmap_model, extract_entry, is_archive,
                             open_archive, read_zip_member)

FILES = {"a.jpg": b"\xff\xd8\xff" + bytes(range(256)) * 40, "sub/b.txt": b"hello\n", "c.bin": bytes(7)}


def _zip(path, files, method=zipfile.ZIP_DEFLATED):
    with zipfile.ZipFile(path, "w", method) as z:
        for name, data in files.items():
            z.writestr(name, data)
    return path


def _tar(path, files, mode="w:gz"):
    with tarfile.open(path, mode) as t:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    return path


@pytest.mark.parametrize("make", [_zip, _tar], ids=["zip", "tar.gz"])
def test_a_good_archive_round_trips(tmp_path, make):
    path = make(tmp_path / "x.arc", FILES)
    assert is_archive(path)
    with open_archive(path, "x.arc") as arc:
        assert {e.name: e.size for e in arc.entries} == {n: len(d) for n, d in FILES.items()}
        limit = expansion_limit(arc, "x.arc", path.stat().st_size, 1 << 30)
        budget, got = limit, {}
        for e in arc.entries:
            out = io.BytesIO()
            budget -= extract_entry(arc, e, "x.arc", out, budget, limit)
            got[e.name] = out.getvalue()
    assert got == FILES
    assert budget == limit - sum(map(len, FILES.values()))


def test_a_file_that_is_no_archive(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_bytes(b"just text, " * 100)
    assert not is_archive(path)
    with pytest.raises(InputError) as err:
        open_archive(path, "notes.txt")
    assert (err.value.source, err.value.element) == ("notes.txt", "archive")
    assert "not a zip or tar archive" in err.value.problem


def test_a_zip_bomb_is_refused_before_extraction(tmp_path):
    path = _zip(tmp_path / "bomb.zip", {"P1.jpg": bytes(64 << 20)})  # 64 MiB of zeros: ~65 KB deflated
    size = path.stat().st_size
    assert (64 << 20) > MAX_EXPANSION_RATIO * size
    with open_archive(path, "bomb.zip") as arc:
        with pytest.raises(ExpansionLimit) as err:
            expansion_limit(arc, "bomb.zip", size, 4 << 30)
    assert (err.value.source, err.value.element) == ("bomb.zip", "archive")
    assert f"{MAX_EXPANSION_RATIO} times the archive's {size} bytes" in err.value.problem


def test_a_tar_bomb_stops_at_its_first_huge_header(tmp_path):
    """A member declaring far more than the ratio allows: refused while the headers are read."""
    body = tarfile.TarInfo("P1.jpg")
    body.size = 1 << 30
    path = tmp_path / "bomb.tar.gz"
    path.write_bytes(gzip.compress(body.tobuf(format=tarfile.USTAR_FORMAT) + bytes(1 << 20)))
    with pytest.raises(ExpansionLimit) as err:
        open_archive(path, "bomb.tar.gz")
    assert (err.value.source, err.value.element) == ("bomb.tar.gz", "P1.jpg")
    assert "declared by the first 1 members" in err.value.problem


def test_extraction_counts_what_comes_out(tmp_path):
    path = _zip(tmp_path / "x.zip", {"a.jpg": bytes(1000), "b.jpg": bytes(1000)})
    with open_archive(path, "x.zip") as arc:
        budget = 1500  # the two entries hold 2000 bytes: the second one passes the budget
        budget -= extract_entry(arc, arc.entries[0], "x.zip", io.BytesIO(), budget, 1500)
        with pytest.raises(ExpansionLimit) as err:
            extract_entry(arc, arc.entries[1], "x.zip", io.BytesIO(), budget, 1500)
    assert (err.value.element, err.value.problem) == ("b.jpg", "the archive expands past 1500 bytes (counted while "
                                                                "extracting)")


@pytest.mark.parametrize("make", [_zip, _tar], ids=["zip", "tar.gz"])
@pytest.mark.parametrize("member, problem", [("../evil.jpg", "path with '..' in archive"),
                                             ("a/../../evil.jpg", "path with '..' in archive"),
                                             ("/etc/evil.jpg", "absolute path in archive"),
                                             ("C:/evil.jpg", "absolute path in archive")])
def test_a_path_traversal_member_is_refused(tmp_path, make, member, problem):
    path = make(tmp_path / "x.arc", {"ok.jpg": b"1", member: b"2"})
    with pytest.raises(InputError) as err:
        open_archive(path, "x.arc")
    assert (err.value.source, err.value.problem) == ("x.arc", problem)
    assert err.value.element.replace("\\", "/").lstrip("/") == member.lstrip("/")


def test_links_are_refused(tmp_path):
    path = tmp_path / "x.tar"
    with tarfile.open(path, "w") as t:
        link = tarfile.TarInfo("b.jpg")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        t.addfile(link)
    with pytest.raises(InputError, match="link in archive"):
        open_archive(path, "x.tar")


def test_a_too_large_zip_member_is_refused(tmp_path):
    path = _zip(tmp_path / "p.psz", {"doc.xml": b"<document/>" * 200})
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("doc.xml")
        assert read_zip_member(z, info, "p.psz", 1 << 20, "the project document") == b"<document/>" * 200
        assert read_zip_member(z, info, "p.psz", None, "the project document") == b"<document/>" * 200
        with pytest.raises(ExpansionLimit) as err:
            read_zip_member(z, info, "p.psz", 1000, "the project document")
    assert (err.value.source, err.value.element) == ("p.psz", "doc.xml")
    assert err.value.problem == "the project document declares 2200 bytes, over the 1000 bytes it may expand to"


def test_a_colmap_model_is_found_and_extracted(tmp_path):
    model = {"sparse/0/cameras.txt": b"# cameras\n", "sparse/0/images.txt": b"# images\n",
             "sparse/0/points3D.txt": b"# not extracted\n", "__MACOSX/sparse/0/._cameras.txt": b"junk"}
    path = _zip(tmp_path / "model.zip", model)
    dest, members = extract_colmap_model(path, "model.zip", tmp_path / "out")
    assert sorted(p.name for p in dest.iterdir()) == ["cameras.txt", "images.txt"]
    assert (dest / "images.txt").read_bytes() == b"# images\n"
    assert members == {"cameras.txt": "sparse/0/cameras.txt", "images.txt": "sparse/0/images.txt"}


def test_an_archive_without_a_colmap_model_says_what_it_found(tmp_path):
    path = _tar(tmp_path / "model.tar.gz", {"m/cameras.txt": b"x"})
    with pytest.raises(InputError) as err:
        extract_colmap_model(path, "model.tar.gz", tmp_path / "out")
    assert err.value.source == "model.tar.gz" and err.value.problem.endswith("found only m/cameras.txt")
