"""Metashape projects laid out like a real Metashape 1.7.0 project (issue 25): `<document version="1.2.0">` in
the .psx and project.zip, `<chunk version="1.2.0">` in chunk.zip, the saving software's version only in
project.zip's `<meta>`; multi-frame chunks; user XML with DTDs or entities refused (defusedxml)."""
from __future__ import annotations

import io
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest

from core.errors import InputError
from core.io.cameras import load_cameras
from core.io.metashape import parse_metashape_xml, read_metashape_xml
from core.io.metashape_project import read_metashape_project, read_project_mesh
from core.io.ply import write_ply
from reeflift.cli import main
from tests.test_markers import TARGETS, _cameras, _document

SCHEMA = "1.2.0"  # what a real 1.7.0 project writes in every document's version attribute
META = {"Info/LastSavedDateTime": "2021-03-02T10:11:12Z", "Info/LastSavedSoftwareVersion": "1.7.0.11736",
        "Info/OriginalDateTime": "2021-03-01T08:00:00Z", "Info/OriginalSoftwareVersion": "1.7.0.11736"}


def _zip(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


def _tree(tmp_path, export, meta: dict | None = META, n_frames: int = 1) -> dict[str, bytes]:
    """path -> bytes of a one-chunk project of the exported chunk `export` (a 1.7.0 camera XML: <f>, offsets,
    Metashape's tangential order), every document versioned with the schema's 1.2.0. Frame k's photos are
    named IMG_i_fk and it carries a mesh of k+1 triangles; frame 0 carries the markers."""
    root = ET.parse(export).getroot()
    chunk = root.find("chunk")
    chunk.set("version", SCHEMA)
    chunk.set("label", "Chunk 1")
    frame_markers = chunk.find("frames/frame/markers")
    chunk.remove(chunk.find("frames"))
    frames = ET.SubElement(chunk, "frames", next_id=str(n_frames))
    files = {}
    for k in range(n_frames):
        ET.SubElement(frames, "frame", id=str(k), path=f"{k}/frame.zip")
        frame = ET.Element("frame", version=SCHEMA)
        cams = ET.SubElement(frame, "cameras")
        for c in chunk.iter("camera"):
            cam = ET.SubElement(cams, "camera", camera_id=c.get("id"))
            ET.SubElement(cam, "photo", path=f"../../../photos/{c.get('label')}_f{k}.JPG")
        if k == 0 and frame_markers is not None:
            frame.append(frame_markers)
        ET.SubElement(frame, "model", path="model/model.zip")
        ply = tmp_path / f"mesh{k}.ply"
        faces = np.arange(3 * (k + 1)).reshape(-1, 3)
        write_ply(ply, np.random.default_rng(k).normal(size=(3 * (k + 1), 3)), faces)
        files[f"0/{k}/model/model.zip"] = _zip({"mesh.ply": ply.read_bytes()})
        files[f"0/{k}/frame.zip"] = _zip({"doc.xml": ET.tostring(frame)})
    files["0/chunk.zip"] = _zip({"doc.xml": ET.tostring(chunk)})
    project = ET.Element("document", version=SCHEMA)
    chunks = ET.SubElement(project, "chunks", next_id="1", active_id="0")
    ET.SubElement(chunks, "chunk", id="0", path="0/chunk.zip")
    if meta is not None:
        m = ET.SubElement(project, "meta")
        for name, value in meta.items():
            ET.SubElement(m, "property", name=name, value=value)
    files["doc.xml"] = ET.tostring(project)
    return files


def _psz(tmp_path, files):
    path = tmp_path / "reef.psz"
    path.write_bytes(_zip(files))
    return path


def _psx(tmp_path, files):
    path = tmp_path / "reef.psx"
    path.write_text(f'<?xml version="1.0" encoding="UTF-8"?>\n<document version="{SCHEMA}" '
                    'path="{projectname}.files/project.zip"/>\n')
    folder = tmp_path / "reef.files"
    for name, data in files.items():
        target = folder / ("project.zip" if name == "doc.xml" else name)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(_zip({"doc.xml": data}) if name == "doc.xml" else data)
    return path


@pytest.fixture
def export(tmp_path):
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    return _document(tmp_path, _cameras(), bars=[("marker_ids", "0 1", 0.5 * d12)], name="export.xml")


@pytest.mark.parametrize("kind", ["psx", "psz"])
def test_a_1_7_project_with_schema_1_2_reads_like_its_export(tmp_path, export, kind):
    """Today's main refused this: `pre-1.4 calibration uses <fx>/<fy>, found <f>` (the schema's 1.2.0 taken
    for the software's version)."""
    path = (_psx if kind == "psx" else _psz)(tmp_path, _tree(tmp_path, export))
    want = read_metashape_xml(export)
    got = load_cameras(path)
    assert got.format == "metashape-project" and got.format_version == "1.7.0.11736"
    assert got.schema_version == SCHEMA and "LastSavedSoftwareVersion" in got.version_source
    assert sorted(got) == sorted(want)
    for label, cam in want.items():
        assert got[label].intrinsics == cam.intrinsics  # offsets, b1, and p1/p2 swapped as 1.4+ writes them
        np.testing.assert_array_equal(got[label].pose, cam.pose)
    assert any(got[k].intrinsics.distortion.p1 != 0 for k in got)  # the swap is exercised
    for mid, m in want.markers.items():
        np.testing.assert_allclose(got.markers[mid].position, m.position, atol=1e-12)
        assert got.markers[mid].rms_px < 1e-6
    assert got.metres_per_unit == pytest.approx(0.5)
    assert not any("decided from" in w for w in got.warnings)


def test_original_version_is_used_when_last_saved_is_missing(tmp_path, export):
    meta = {"Info/OriginalSoftwareVersion": "1.7.0.11736"}
    got = read_metashape_project(_psz(tmp_path, _tree(tmp_path, export, meta)))
    assert got.format_version == "1.7.0.11736" and "OriginalSoftwareVersion" in got.version_source


def test_a_pre_1_4_software_version_rules_over_the_content(tmp_path, export):
    meta = {"Info/LastSavedSoftwareVersion": "1.2.6.2834"}
    with pytest.raises(InputError) as exc:
        read_metashape_project(_psz(tmp_path, _tree(tmp_path, export, meta)))
    assert "pre-1.4 calibration uses <fx>/<fy>, found <f>" in exc.value.problem


def test_without_meta_the_layout_comes_from_the_content_and_is_said(tmp_path, export):
    got = read_metashape_project(_psz(tmp_path, _tree(tmp_path, export, meta=None)))
    want = read_metashape_xml(export)
    assert all(got[k].intrinsics == want[k].intrinsics for k in want)
    assert got.format_version == SCHEMA and "not named" in got.version_source
    said = [w for w in got.warnings if "decided from" in w]
    assert len(said) == 1 and "1.4+ (<f>)" in said[0]


def test_a_multi_frame_chunk_is_refused_with_its_frame_count_or_read_at_a_frame(tmp_path, export, capsys):
    path = _psz(tmp_path, _tree(tmp_path, export, n_frames=3))
    with pytest.raises(InputError) as exc:
        read_metashape_project(path)
    assert "3 frames" in exc.value.problem and "--frame" in exc.value.problem
    one = read_metashape_project(path, frame=1)
    assert one.frame_id == 1 and one.photos["IMG_0"].endswith("IMG_0_f1.JPG") and one.mesh_member == "0/1/model/model.zip"
    assert all(m.projections == [] for m in one.markers.values())  # frame 1 has no marker projections
    zero = read_metashape_project(path, frame=0)
    assert all(m.position is not None for m in zero.markers.values())
    ply, _ = read_project_mesh(path, frame=2)
    assert b"element face 3" in ply
    with pytest.raises(InputError) as exc:
        read_metashape_project(path, frame=7)
    assert "no frame with id 7" in exc.value.problem and "3 frame(s)" in exc.value.problem
    assert main(["cameras", "info", str(path)]) == 2
    assert "3 frames" in capsys.readouterr().err
    assert main(["cameras", "info", str(path), "--frame", "2", "--json"]) == 0
    assert '"frame": 2' in capsys.readouterr().out
    with pytest.raises(InputError):
        load_cameras(export, frame=0)  # a frame is chosen in projects only


BOMB = b"""<?xml version="1.0"?>
<!DOCTYPE document [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]>
<document version="1.4.0"><chunk label="&b;"><sensors/><cameras/></chunk></document>"""
DTD_ONLY = b"""<?xml version="1.0"?>
<!DOCTYPE document SYSTEM "http://example.invalid/metashape.dtd">
<document version="1.4.0"><chunk><sensors/><cameras/></chunk></document>"""


@pytest.mark.parametrize("text", [BOMB, DTD_ONLY], ids=["entities", "external-dtd"])
def test_dtds_and_entities_are_refused_naming_the_file(tmp_path, text):
    """Expat alone expands the internal entities (and today's main reads both documents)."""
    with pytest.raises(InputError) as exc:
        parse_metashape_xml(text, "bomb.xml")
    assert exc.value.source == "bomb.xml" and "refused" in exc.value.problem
    cams = tmp_path / "cameras.xml"
    cams.write_bytes(text)
    with pytest.raises(InputError) as exc:
        load_cameras(cams)
    assert exc.value.source == str(cams)


def test_project_documents_with_a_dtd_are_refused(tmp_path, export):
    files = _tree(tmp_path, export)
    files["doc.xml"] = b'<!DOCTYPE document [<!ENTITY x "1.2.0">]>' + files["doc.xml"]
    with pytest.raises(InputError) as exc:
        read_metashape_project(_psz(tmp_path, files))
    assert exc.value.element == "doc.xml" and "refused" in exc.value.problem
    chunk_doc = zipfile.ZipFile(io.BytesIO(_tree(tmp_path, export)["0/chunk.zip"])).read("doc.xml")
    files = _tree(tmp_path, export)
    files["0/chunk.zip"] = _zip({"doc.xml": b'<!DOCTYPE chunk [<!ENTITY e "x">]>' + chunk_doc})
    with pytest.raises(InputError) as exc:
        read_metashape_project(_psx(tmp_path, files))
    assert exc.value.source.endswith("reef.psx") and exc.value.element == "0/chunk.zip/doc.xml"


def test_cameras_info_says_which_version_the_layout_followed(tmp_path, export, capsys):
    path = _psx(tmp_path, _tree(tmp_path, export))
    assert main(["cameras", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "metashape-project 1.7.0.11736 (from Info/LastSavedSoftwareVersion; project schema 1.2.0)" in out
    assert "chunk:    'Chunk 1', frame 0" in out
