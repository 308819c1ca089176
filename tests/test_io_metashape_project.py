"""Metashape projects (.psx + .files, .psz) built here from an exported chunk: the same cameras, markers
and scale as the export, chunk choice, the mesh, and every missing piece refused by name."""
from __future__ import annotations

import copy
import io
import shutil
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest

from core.errors import InputError
from core.io.cameras import load_cameras
from core.io.metashape import read_metashape_xml
from core.io.metashape_project import read_metashape_project, read_project_mesh
from core.io.ply import write_ply
from reeflift.cli import main
from tests.test_markers import TARGETS, _cameras, _document


def _zip(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


def _project_files(tmp_path, export, with_mesh: bool = True) -> dict[str, bytes]:
    """The project tree (path -> bytes) of two chunks: 'Chunk 1' (the export) and 'Other' (active)."""
    root = ET.parse(export).getroot()
    version = root.get("version")
    chunk = root.find("chunk")
    chunk.set("version", version)
    frame_markers = chunk.find("frames/frame/markers")  # None in an export without markers
    if chunk.find("frames") is not None:
        chunk.remove(chunk.find("frames"))
    frames = ET.SubElement(chunk, "frames", next_id="1")
    ET.SubElement(frames, "frame", id="0", path="0/frame.zip")
    frame = ET.Element("frame", version=version)
    cams = ET.SubElement(frame, "cameras")
    for c in chunk.iter("camera"):
        cam = ET.SubElement(cams, "camera", camera_id=c.get("id"))
        ET.SubElement(cam, "photo", path=f"../../../../photos/{c.get('label')}.JPG")
    if frame_markers is not None:
        frame.append(frame_markers)
    files = {}
    if with_mesh:
        ET.SubElement(frame, "model", path="model/model.zip")
        ply = tmp_path / "mesh.ply"
        write_ply(ply, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]))
        files["0/0/model/model.zip"] = _zip({"mesh.ply": ply.read_bytes()})
    other = copy.deepcopy(chunk)
    other.set("label", "Other")
    other.remove(other.find("frames"))
    for cam in list(other.find("cameras"))[1:]:
        other.find("cameras").remove(cam)
    files["0/chunk.zip"] = _zip({"doc.xml": ET.tostring(chunk)})
    files["0/0/frame.zip"] = _zip({"doc.xml": ET.tostring(frame)})
    files["1/chunk.zip"] = _zip({"doc.xml": ET.tostring(other)})
    project = ET.Element("document", version=version)
    chunks = ET.SubElement(project, "chunks", next_id="2", active_id="1")
    ET.SubElement(chunks, "chunk", id="0", path="0/chunk.zip")
    ET.SubElement(chunks, "chunk", id="1", path="1/chunk.zip")
    files["doc.xml"] = ET.tostring(project)
    return files


def _psz(tmp_path, files) -> object:
    path = tmp_path / "survey.psz"
    path.write_bytes(_zip(files))
    return path


def _psx(tmp_path, files) -> object:
    path = tmp_path / "survey.psx"
    path.write_text('<?xml version="1.0" encoding="UTF-8"?>\n'
                    '<document version="1.7.0" path="{projectname}.files/project.zip"/>\n')
    folder = tmp_path / "survey.files"
    for name, data in files.items():
        target = folder / ("project.zip" if name == "doc.xml" else name)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(_zip({"doc.xml": data}) if name == "doc.xml" else data)
    return path


@pytest.fixture
def export(tmp_path):
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    return _document(tmp_path, _cameras(), bars=[("marker_ids", "0 1", 0.5 * d12)], name="export.xml")


@pytest.mark.parametrize("kind", ["psz", "psx"])
def test_project_reads_like_its_export(tmp_path, export, kind):
    files = _project_files(tmp_path, export)
    path = (_psz if kind == "psz" else _psx)(tmp_path, files)
    want = read_metashape_xml(export)
    got = load_cameras(path, chunk="Chunk 1")
    assert got.format == "metashape-project" and sorted(got) == sorted(want)
    for label, cam in want.items():
        np.testing.assert_array_equal(got[label].pose, cam.pose)
        assert got[label].intrinsics == cam.intrinsics
        assert (got[label].rolling_shutter is None) == (cam.rolling_shutter is None)
    assert got.metres_per_unit == pytest.approx(0.5) and want.metres_per_unit == pytest.approx(0.5)
    for mid, m in want.markers.items():
        np.testing.assert_allclose(got.markers[mid].position, m.position, atol=1e-12)
    assert got.photos["IMG_0"] == "../../../../photos/IMG_0.JPG"
    assert got.mesh_member == "0/0/model/model.zip"
    mesh, _ = read_project_mesh(path, chunk_label="Chunk 1")
    assert mesh.startswith(b"ply")


def test_active_chunk_is_the_default_and_unknown_labels_are_listed(tmp_path, export):
    path = _psz(tmp_path, _project_files(tmp_path, export))
    cs = read_metashape_project(path)
    assert list(cs) == ["IMG_0"] and cs.mesh_member is None
    with pytest.raises(InputError) as exc:
        read_metashape_project(path, "Nope")
    assert "'Chunk 1'" in exc.value.problem and "'Other'" in exc.value.problem
    with pytest.raises(InputError) as exc:
        read_project_mesh(path)
    assert "no mesh" in exc.value.problem


@pytest.mark.parametrize("missing", ["0/0/frame.zip", "0/chunk.zip", "doc.xml"])
def test_missing_pieces_are_named(tmp_path, export, missing):
    files = _project_files(tmp_path, export)
    del files[missing]
    with pytest.raises(InputError) as exc:
        read_metashape_project(_psz(tmp_path, files), "Chunk 1")
    assert exc.value.element == missing and "missing" in exc.value.problem


def test_psx_without_its_folder_and_unknown_versions_are_refused(tmp_path, export):
    path = _psx(tmp_path, _project_files(tmp_path, export))
    shutil.rmtree(tmp_path / "survey.files")
    with pytest.raises(InputError) as exc:
        read_metashape_project(path)
    assert "survey.files/" in exc.value.problem
    files = _project_files(tmp_path, export)
    files["doc.xml"] = files["doc.xml"].replace(b'version="1.7.0"', b'version="3.0.0"')
    with pytest.raises(InputError) as exc:
        read_metashape_project(_psz(tmp_path, files))
    assert "3.0.0" in exc.value.problem


def test_chunk_option_elsewhere_is_refused_and_cli_reads_projects(tmp_path, export, capsys):
    with pytest.raises(InputError):
        load_cameras(export, chunk="Chunk 1")
    path = _psz(tmp_path, _project_files(tmp_path, export))
    assert main(["cameras", "info", str(path), "--chunk", "Chunk 1"]) == 0
    out = capsys.readouterr().out
    assert "metashape-project 1.7.0" in out and "6 aligned" in out and "markers:  5, 5 triangulated" in out
    assert main(["cameras", "info", str(path), "--chunk", "Nope"]) == 2
