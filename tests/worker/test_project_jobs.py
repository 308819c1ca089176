"""A Metashape project archive (.psz) end to end with real processes (uvicorn API + Celery worker on
PostgreSQL + Redis): the tiny synthetic survey packed into a project (its cameras, its mesh in the chunk's
internal frame, photos named from another folder), uploaded as both cameras and mesh, gives a pipeline job
the same colonies as the same survey uploaded as Metashape XML + PLY."""
from __future__ import annotations

import json
import uuid
import xml.etree.ElementTree as ET
import zipfile
from collections import Counter
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from core.io.metashape import read_metashape_xml
from core.io.ply import read_ply, write_ply
from tests.test_io_metashape_project import _project_files, _psz, _zip

pytestmark = pytest.mark.timeout(600)

PIPELINE = {"detections": "oracle", "method": "consensus", "tau_merge": 0.6}


def tiny_project(survey_dir: Path, out: Path) -> Path:
    """survey.psz in `out` holding the survey's cameras.xml as chunk 'Chunk 1' (the active chunk is another),
    its mesh.ply moved into the chunk's internal frame (as Metashape stores models) and each camera's photo
    path a Windows path ending in the name of its image."""
    export = survey_dir / "cameras.xml"
    out.mkdir(parents=True, exist_ok=True)
    files = _project_files(out, export)
    to_world = read_metashape_xml(export).chunk_to_world
    assert to_world is not None and abs(np.linalg.det(to_world[:3, :3])) != 1.0  # a scaled chunk: the frame matters
    ply = read_ply(survey_dir / "mesh.ply")
    world = np.stack([ply.vertex[c] for c in "xyz"], axis=1)
    internal = (world - to_world[:3, 3]) @ np.linalg.inv(to_world[:3, :3]).T
    write_ply(out / "internal.ply", internal, np.asarray(ply.face_polygons),
              face_properties={"label": ply.face["label"]})
    files["0/0/model/model.zip"] = _zip({"mesh.ply": (out / "internal.ply").read_bytes()})
    images = {p.stem: p.name for p in (survey_dir / "images").iterdir()}
    labels = {c.get("id"): c.get("label") for c in ET.parse(export).getroot().iter("camera")}
    frame = ET.fromstring(zipfile.ZipFile(BytesIO(files["0/0/frame.zip"])).read("doc.xml"))
    for cam in frame.findall("cameras/camera"):
        cam.find("photo").set("path", "D:\\reef\\DCIM\\" + images[labels[cam.get("camera_id")]])
    files["0/0/frame.zip"] = _zip({"doc.xml": ET.tostring(frame)})
    return _psz(out, files)


@pytest.fixture(scope="module")
def stack(make_stack):
    st = make_stack("pg")
    try:
        st.start_api()
        st.start_worker(concurrency=1)
        yield st
    finally:
        st.stop()


def _run(stack, survey_id: int) -> list:
    job = stack.client.submit_job(survey_id, "pipeline", PIPELINE)
    j = stack.wait(job["id"], timeout=180)
    assert j["state"] == "succeeded", f"{j['error']}\n{j['traceback'] or ''}{j['log']}" + stack.worker_logs()
    return stack.colonies_of(job["id"])


def test_a_psz_as_cameras_and_mesh_gives_the_colonies_of_its_xml_and_ply(stack, tiny_survey, expected_colonies,
                                                                          tmp_path):
    c = stack.client
    plain = stack.seed_survey(tiny_survey, "xml")["survey"]
    site = c.create_site(f"site-psz-{uuid.uuid4().hex[:4]}")
    sid = c.create_survey(site["id"], "psz", "2024-05-01")["id"]
    psz = tiny_project(tiny_survey["dir"], tmp_path / "project")
    cams = c.upload_cameras(sid, psz, chunk="Chunk 1")["files"][0]["meta"]
    n_cams = len(list((tiny_survey["dir"] / "images").iterdir()))
    assert cams["format"] == "metashape-project" and cams["chunk"] == "Chunk 1" and cams["n_aligned"] == n_cams
    mesh = c.upload_mesh(sid, psz, chunk="Chunk 1")["files"][0]
    assert mesh["original_name"] == "survey.psz:mesh.ply" and mesh["meta"]["chunk"] == "Chunk 1"
    c.upload_images(sid, tiny_survey["dir"] / "images")
    # the detections name their images by file name (no annotations.json in this survey to give ids)
    ann = json.loads((tiny_survey["dir"] / "annotations.json").read_text())
    names = {im["id"]: im["file_name"] for im in ann["images"]}
    dets = [{**{k: v for k, v in d.items() if k != "image_id"}, "file_name": names[d["image_id"]]}
            for d in json.loads(Path(tiny_survey["detections"]).read_text())]
    (tmp_path / "oracle.json").write_text(json.dumps(dets))
    c.upload_detections(sid, "oracle", tmp_path / "oracle.json")
    summary = c.survey_summary(sid)
    assert not [w for w in summary["warnings"] if "no uploaded image" in w or "no aligned camera" in w], summary
    assert summary["ready"]["pipeline"] and summary["units"] == "m"
    assert summary["metres_per_unit"] == pytest.approx(c.survey_summary(plain["id"])["metres_per_unit"], rel=1e-9)

    want, got = _run(stack, plain["id"]), _run(stack, sid)
    assert len(want) == expected_colonies["n"] and Counter(x.class_name for x in want) == expected_colonies["classes"]
    assert len(got) == len(want) and Counter(x.class_name for x in got) == Counter(x.class_name for x in want)
    fields = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
    a = np.array([[getattr(x, f) for f in fields] for x in want])
    b = np.array([[getattr(x, f) for f in fields] for x in got])
    # pair each colony with its nearest box of the same class; the mesh went internal and back: round-off only
    cost = np.abs(a[:, None] - b[None]).max(axis=2) + 1e9 * np.array(
        [[x.class_name != y.class_name for y in got] for x in want])
    rows, cols = linear_sum_assignment(cost)
    np.testing.assert_allclose(b[cols], a[rows], atol=1e-6)
    np.testing.assert_allclose([got[j].surface_area for j in cols], [want[i].surface_area for i in rows], rtol=1e-6)
