"""Surveys whose cameras are a Metashape project: the project found in the folder, its mesh placed in the
cameras' world frame, images matched to cameras by their photo's file name, `--chunk` on the CLI."""
from __future__ import annotations

import io
import json
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from core.errors import InputError
from core.io.ply import write_ply
from core.survey import load_survey
from reeflift.cli import main
from tests.test_io_metashape_project import _project_files, _psx, _psz, _zip
from tests.test_markers import TARGETS, _cameras, _document

# Chunk internal frame -> world: a scaled, rotated, shifted chunk, as a referenced Metashape chunk has.
T = np.eye(4)
T[:3, :3] = 2.5 * Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
T[:3, 3] = [40.0, -12.0, 3.0]
FACES = np.array([[0, 1, 2], [0, 2, 3], [1, 2, 4]])


def _photo_name(i: int) -> str:
    return f"DJI_{i + 101:04d}.JPG"


def _survey(tmp_path, kind="psz", images=True):
    """A folder with a project (chunk 'Chunk 1' transformed by T; photos DJI_0101.JPG.. for cameras IMG_0..)
    and images/ holding those photos; the project's mesh has the targets as vertices (internal frame)."""
    export = _document(tmp_path, _cameras(), chunk_transform=T, name="export.xml")
    files = _project_files(tmp_path, export)
    frame = ET.fromstring(zipfile.ZipFile(io.BytesIO(files["0/0/frame.zip"])).read("doc.xml"))
    for cam in frame.findall("cameras/camera"):
        cam.find("photo").set("path", "D:\\survey\\DCIM\\" + _photo_name(int(cam.get("camera_id"))))
    files["0/0/frame.zip"] = _zip({"doc.xml": ET.tostring(frame)})
    internal = (TARGETS - T[:3, 3]) @ np.linalg.inv(T[:3, :3]).T
    write_ply(tmp_path / "internal.ply", internal, FACES, face_properties={"label": np.array([0, 1, 2])})
    files["0/0/model/model.zip"] = _zip({"mesh.ply": (tmp_path / "internal.ply").read_bytes()})
    root = tmp_path / "survey"
    root.mkdir()
    path = (_psz if kind == "psz" else _psx)(root, files)
    if images:
        (root / "images").mkdir()
        for i in range(6):
            Image.new("RGB", (40, 30), (i * 30, 90, 120)).save(root / "images" / _photo_name(i))
    return root, path


@pytest.mark.parametrize("kind", ["psz", "psx"])
def test_the_folder_s_project_gives_cameras_mesh_in_their_frame_and_image_matches(tmp_path, kind):
    root, path = _survey(tmp_path, kind)
    survey = load_survey(root, chunk="Chunk 1")
    assert survey.cameras.format == "metashape-project" and survey.cameras.chunk_label == "Chunk 1"
    # The mesh came out of model.zip in the chunk's internal frame and now lies where the markers are.
    np.testing.assert_allclose(survey.mesh.vertices, TARGETS, atol=1e-9)
    np.testing.assert_array_equal(survey.mesh.face_labels, [0, 1, 2])
    for j, m in survey.cameras.markers.items():
        np.testing.assert_allclose(m.position, TARGETS[j], atol=1e-9)
    # Images are named after the photos (DJI_...), cameras after something else (IMG_...).
    assert {im.file_name: im.camera_label for im in survey.images.values()} == \
        {_photo_name(i): f"IMG_{i}" for i in range(6)}
    assert survey.warnings == []
    # The same through an explicit cameras path, and a mesh file in the folder wins over the project's.
    write_ply(root / "mesh.ply", TARGETS + 1.0, FACES)
    again = load_survey(root, cameras_path=path, chunk="Chunk 1")
    np.testing.assert_allclose(again.mesh.vertices, TARGETS + 1.0)


def test_the_default_chunk_is_the_active_one_and_its_missing_mesh_is_named(tmp_path):
    root, _ = _survey(tmp_path)
    with pytest.raises(InputError) as exc:
        load_survey(root)  # the active chunk 'Other' has no mesh
    assert exc.value.element == "model" and "no mesh" in exc.value.problem
    with pytest.raises(InputError) as exc:
        load_survey(root, chunk="Nope")
    assert "'Chunk 1'" in exc.value.problem


def test_two_projects_in_one_folder_are_refused_by_name(tmp_path):
    root, path = _survey(tmp_path)
    (root / "copy.psz").write_bytes(path.read_bytes())
    with pytest.raises(InputError) as exc:
        load_survey(root)
    assert "copy.psz" in exc.value.problem and "survey.psz" in exc.value.problem


def test_run_and_evaluate_take_a_project_and_a_chunk(tmp_path, capsys):
    root, path = _survey(tmp_path)
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps([{"file_name": _photo_name(0), "category_id": 1, "bbox": [5, 5, 10, 8],
                                 "score": 0.9}]))
    out = tmp_path / "out"
    assert main(["run", str(root), "--cameras", str(path), "--chunk", "Chunk 1", "--detections", str(dets),
                 "--method", "base", "--out", str(out)]) == 0
    assert json.loads((out / "colonies.json").read_text())["units"] == "m"  # the chunk transform's scale
    assert main(["run", str(root), "--chunk", "Nope", "--detections", str(dets), "--out", str(out)]) == 2
    assert "no chunk labelled 'Nope'" in capsys.readouterr().err
