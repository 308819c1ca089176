"""Metashape project archives (.psz) through HTTP: cameras of a chosen chunk, its mesh extracted into the
cameras' frame, images named after the project's photos, the worker's materialized folder loading them,
and every refusal naming the file, the element and the problem (413 past the archive expansion limits)."""
from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from data import TEST_MAX_UPLOAD

from core.io.ply import read_ply
from services.worker.materialize import load_materialized, materialize_survey
from tests.api.test_client_cli import _one_backend, _one_line, cli, served  # noqa: F401 - `served` is a fixture
from tests.test_io_metashape_project import _zip
from tests.test_markers import TARGETS
from tests.test_survey_project import _photo_name, _survey

API = "/api/v1"


def _put(client, h, sid, what, name, blob, chunk=None, method="put"):
    return getattr(client, method)(f"{API}/surveys/{sid}/{what}", files={"file": (name, blob)}, headers=h,
                                   data={"chunk": chunk} if chunk is not None else None)


@pytest.fixture
def psz(tmp_path):
    root, path = _survey(tmp_path)
    return root, path.read_bytes()


def test_psz_cameras_mesh_and_photo_named_images_load_in_the_worker(client, aw, ar, new_survey, app, psz,
                                                                     session_factory, tmp_path):
    root, blob = psz
    _, sid = new_survey()
    r = _put(client, aw, sid, "cameras", "reef.psz", blob, chunk="Chunk 1")
    assert r.status_code == 200, r.text
    meta = r.json()["files"][0]["meta"]
    assert meta["chunk"] == "Chunk 1" and meta["n_aligned"] == 6 and meta["format"] == "metashape-project"
    assert meta["metres_per_unit"] == 1.0 and meta["photos"]["IMG_0"] == _photo_name(0)
    # images are named after the photos, not after the camera labels
    files = [("files", (_photo_name(i), (root / "images" / _photo_name(i)).read_bytes())) for i in range(6)]
    r = client.post(f"{API}/surveys/{sid}/images", files=files, headers=aw)
    assert r.status_code == 201, r.text
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert not [w for w in summ["warnings"] if "no uploaded image" in w], summ["warnings"]
    # a detection set naming the photos resolves their sizes from the cameras (4000 x 3000 px)
    dets = b'[{"file_name": "DJI_0101.JPG", "category_id": 1, "bbox": [3000, 2000, 500, 400], "score": 0.9}]'
    r = client.post(f"{API}/surveys/{sid}/detections", params={"name": "d"}, files={"file": ("d.json", dets)},
                    headers=aw)
    assert r.status_code == 201, r.text
    outside = dets.replace(b"[3000, 2000,", b"[4700, 2000,")  # past the 4000 px width: known only by the photo
    r = client.post(f"{API}/surveys/{sid}/detections", params={"name": "e"}, files={"file": ("e.json", outside)},
                    headers=aw)
    assert r.status_code == 422 and r.json()["detail"]["element"].startswith("detections[0].bbox"), r.text
    r = _put(client, aw, sid, "mesh", "reef.psz", blob, chunk="Chunk 1")
    assert r.status_code == 200, r.text
    f = r.json()["files"][0]
    assert f["meta"]["n_faces"] == 3 and f["meta"]["chunk"] == "Chunk 1" and f["original_name"] == "reef.psz:mesh.ply"
    ply = read_ply(app.state.store.local_path(f["sha256"]))
    np.testing.assert_allclose(np.stack([ply.vertex[c] for c in "xyz"], axis=1), TARGETS, atol=1e-9)
    # what a job's worker does: the survey's folder from the store, then load_survey on it
    with session_factory() as session:
        m = materialize_survey(session, app.state.store, sid, tmp_path / "job")
    survey = load_materialized(m)
    assert survey.cameras.chunk_label == "Chunk 1" and survey.metres_per_unit == 1.0
    np.testing.assert_allclose(survey.mesh.vertices, TARGETS, atol=1e-9)
    assert sorted(im.camera_label for im in survey.images.values()) == [f"IMG_{i}" for i in range(6)]


@pytest.mark.parametrize("what,name,chunk,element,problem", [
    ("cameras", "reef.psz", "Nope", "chunk", "no chunk labelled 'Nope'"),
    ("mesh", "reef.psz", None, "model", "no mesh"),  # the active chunk 'Other' has none
    ("mesh", "reef.psz", "Nope", "chunk", "no chunk labelled 'Nope'"),
    ("cameras", "reef.psx", None, "file", "upload the project as one .psz"),
    ("mesh", "reef.psx", None, "file", "upload the project as one .psz"),
    ("cameras", "cameras.xml", "Chunk 1", "chunk", "only be chosen in a Metashape project"),
])
def test_refusals_name_file_element_and_problem(client, aw, ar, new_survey, app, psz, what, name, chunk, element,
                                                problem):
    _, sid = new_survey()
    r = _put(client, aw, sid, what, name, psz[1], chunk=chunk)
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["file"] == name and d["element"] == element and problem in d["problem"], d
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["present"].get("mesh", 0) == 0 and summ["present"].get("cameras", 0) == 0
    assert not [p for p in app.state.store.tmp.rglob("*") if p.is_file()]


def test_a_psz_whose_mesh_expands_past_the_limits_is_413(client, aw, new_survey, app, psz):
    _, sid = new_survey()
    archive = zipfile.ZipFile(io.BytesIO(psz[1]))
    files = {n: archive.read(n) for n in archive.namelist()}
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("mesh.ply", b"ply\n" + b"0" * (4 * TEST_MAX_UPLOAD))
    files["0/0/model/model.zip"] = bomb.getvalue()
    blob = _zip(files)
    assert 50 * len(blob) > TEST_MAX_UPLOAD  # the upload limit, not the ratio, is what it passes
    r = _put(client, aw, sid, "mesh", "bomb.psz", blob, chunk="Chunk 1")
    assert r.status_code == 413, r.text
    d = r.json()["detail"]
    assert d["file"] == "bomb.psz" and d["element"] == "mesh.ply" and f"{TEST_MAX_UPLOAD} bytes" in d["problem"]
    assert not [p for p in app.state.store.tmp.rglob("*") if p.is_file()]


def test_the_python_client_sends_the_chunk(client, keys, new_survey, psz):
    from services.client import ApiError, Client

    root, _ = psz
    _, sid = new_survey()
    with Client(str(client.base_url), keys["a_write"], transport=client._transport) as c:
        r = c.upload_cameras(sid, root / "survey.psz", chunk="Chunk 1")
        assert r["files"][0]["meta"]["chunk"] == "Chunk 1" and r["files"][0]["meta"]["n_aligned"] == 6
        r = c.upload_mesh(sid, root / "survey.psz", chunk="Chunk 1")
        assert r["files"][0]["meta"]["n_faces"] == 3
        with pytest.raises(ApiError) as exc:
            c.upload_mesh(sid, root / "survey.psz")  # the active chunk has no mesh
        assert exc.value.status == 422


def test_a_survey_folder_s_psz_gives_its_mesh_and_cameras(client, keys, new_survey, tmp_path):
    """Client.upload_survey: a folder with a .psz and images/ but no mesh or camera file; `chunk` goes with
    the project only; what cannot be uploaded is named before anything is sent."""
    from core.io.ply import write_ply
    from services.client import ApiError, Client
    from tests.test_survey_project import FACES

    root, _ = _survey(tmp_path)
    _, sid = new_survey()
    with Client(str(client.base_url), keys["a_write"], transport=client._transport) as c:
        said: list[str] = []
        c.upload_survey(sid, root, chunk="Chunk 1", log=said.append)
        assert said[:3] == ["mesh survey.psz", "cameras survey.psz", "images"]
        summ = c.survey_summary(sid)
        assert summ["present"]["mesh"] == 1 and summ["present"]["cameras"] == 1 and summ["present"]["images"] == 6
        assert [f["meta"]["chunk"] for f in c.files(sid, kind="mesh")] == ["Chunk 1"]
        assert summ["n_faces"] == 3 and not [w for w in summ["warnings"] if "no uploaded image" in w]
        with pytest.raises(ApiError) as exc:
            c.upload_survey(sid, root)  # the active chunk 'Other' has no mesh
        assert exc.value.status == 422 and exc.value.detail["element"] == "model"
        # a mesh file of the folder wins; the chunk is then the cameras' alone
        write_ply(root / "mesh.ply", TARGETS, FACES)
        said.clear()
        c.upload_survey(sid, root, chunk="Chunk 1", log=said.append)
        assert said[:2] == ["mesh mesh.ply", "cameras survey.psz"]
        assert [f["original_name"] for f in c.files(sid, kind="mesh")] == ["mesh.ply"]
        (root / "survey.psz").rename(root / "survey.psx")
        with pytest.raises(FileNotFoundError, match=r"no cameras .*survey\.psx is a \.psx project: save it as one "):
            c.upload_survey(sid, root)
        for name in ("a.psz", "b.psz"):
            (root / name).write_bytes((root / "survey.psx").read_bytes())
        with pytest.raises(FileNotFoundError, match=r"2 Metashape projects \(a\.psz, b\.psz\)"):
            c.upload_survey(sid, root)
        (root / "cameras.xml").write_bytes(b"<document/>")
        with pytest.raises(ValueError, match="a chunk is chosen in a Metashape project"):
            c.upload_survey(sid, root, chunk="Chunk 1")


def test_the_cli_uploads_a_survey_folder_with_its_chunk(served, keys, new_survey, tmp_path, db_url):
    _one_backend(db_url)
    root, _ = _survey(tmp_path)
    _, sid = new_survey()
    r = cli("upload", str(sid), "--survey-dir", str(root), "--chunk", "Chunk 1", url=served, key=keys["a_write"])
    assert r.returncode == 0, r.stderr
    assert "uploading mesh survey.psz" in r.stdout and "uploading cameras survey.psz" in r.stdout
    (root / "survey.psz").unlink()
    r = cli("upload", str(sid), "--survey-dir", str(root), url=served, key=keys["a_write"])
    _one_line(r, "no mesh (mesh.ply|obj|off) or cameras (cameras.xml|json|txt)", ".psz")
