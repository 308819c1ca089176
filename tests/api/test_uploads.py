"""Uploads: streaming into the content-addressed store, validation as files land, archives, size limit."""
from __future__ import annotations

import io
import json
import tarfile
import zipfile

import data
import pytest
from data import TEST_MAX_UPLOAD
from sqlalchemy import select

API = "/api/v1"


def _put(client, h, sid, what, files, method="put", params=None):
    return getattr(client, method)(f"{API}/surveys/{sid}/{what}", files=files, headers=h, params=params)


def test_mesh_with_face_property_labels(client, aw, ar, new_survey, app):
    _, sid = new_survey()
    r = _put(client, aw, sid, "mesh", {"file": ("reef.ply", data.PLY_LABELLED)})
    assert r.status_code == 200, r.text
    body = r.json()
    f = body["files"][0]
    assert body["id"] == f["id"] and f["kind"] == "mesh" and f["meta"]["n_faces"] == 2 and f["meta"]["has_labels"]
    blob = app.state.store.local_path(f["sha256"])
    assert blob.read_bytes() == data.PLY_LABELLED
    assert not blob.stat().st_mode & 0o222  # read-only
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["present"]["mesh"] == 1 and summ["mesh_has_labels"] and summ["n_faces"] == 2
    got = client.get(f"{API}/surveys/{sid}/files/{f['id']}/content", headers=ar)
    assert got.status_code == 200 and got.content == data.PLY_LABELLED


def test_mesh_that_does_not_parse(client, aw, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "mesh", {"file": ("broken.ply", data.PLY_BROKEN)})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["file"] == "broken.ply" and d["element"] and d["problem"]
    r = _put(client, aw, sid, "mesh", {"file": ("reef.stl", b"solid x")})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "reef.stl"


def test_label_file_whose_length_is_not_the_face_count(client, aw, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "mesh", {"file": ("reef.ply", data.PLY_LABELLED),
                                        "labels": ("labels.txt", data.LABELS_TOO_SHORT)})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["file"] == "labels.txt" and "2 faces" in d["problem"]


def test_mesh_with_sidecar_labels_and_unlabelled_mesh_warning(client, aw, ar, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "mesh", {"file": ("tri.ply", data.PLY_UNLABELLED)})
    assert r.status_code == 200 and r.json()["warnings"]  # usable, stored with a warning
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert not summ["mesh_has_labels"] and "mesh labels" not in summ["missing"]["pipeline"] and summ["warnings"]
    assert "mesh labels" in summ["missing"]["evaluate"]
    r = _put(client, aw, sid, "mesh", {"file": ("reef.ply", data.PLY_LABELLED), "labels": ("l.txt", data.LABELS_OK)})
    assert r.status_code == 200, r.text
    assert {f["kind"] for f in r.json()["files"]} == {"mesh", "labels"} and r.json()["replaced"] == 1
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["mesh_has_labels"] and summ["present"]["mesh"] == 1 and summ["present"]["labels"] == 1


def test_missing_file_field_is_422_naming_it(client, aw, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "mesh", {"labels": ("l.txt", data.LABELS_OK)})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "file"
    r = client.put(f"{API}/surveys/{sid}/mesh", content=b"not multipart", headers={**aw, "Content-Type": "text/plain"})
    assert r.status_code == 415


def test_cameras_refused_by_load_cameras(client, aw, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "cameras", {"file": ("cameras.xml", b"<html></html>")})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "cameras.xml"
    r = _put(client, aw, sid, "cameras", {"file": ("cameras.xml", b"<document><chunk><cameras>")})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "cameras.xml"


def test_cameras_images_and_their_mismatches(client, aw, ar, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "cameras", {"file": ("cameras.xml", data.metashape_xml(unaligned=("img_009",)))})
    assert r.status_code == 200, r.text
    meta = r.json()["files"][0]["meta"]
    assert meta["labels"] == ["img_000", "img_001"] and meta["unaligned"] == ["img_009"]
    assert any("not aligned" in w for w in r.json()["warnings"])
    # an image no camera names
    r = _put(client, aw, sid, "images", {"files": ("stray.jpg", data.JPEG)}, method="post")
    assert r.status_code == 422 and r.json()["detail"]["file"] == "stray.jpg"
    assert "camera" in r.json()["detail"]["problem"]
    # not an image
    r = _put(client, aw, sid, "images", {"files": ("img_000.jpg", b"hello")}, method="post")
    assert r.status_code == 422 and r.json()["detail"]["element"] == "content"
    # one good image: the other camera has no image -> a warning in the summary
    r = _put(client, aw, sid, "images", [("files", ("img_000.jpg", data.JPEG))], method="post")
    assert r.status_code == 201, r.text
    assert r.json()["files"][0]["name"] == "img_000.jpg" and r.json()["files"][0]["meta"]["camera"] == "img_000"
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["present"]["images"] == 1
    assert any("no uploaded image" in w and "img_001" in w for w in summ["warnings"])
    r = _put(client, aw, sid, "images", [("files", ("img_001.jpg", data.JPEG)), ("files", ("img_000.jpg", data.JPEG + b"x"))],
             method="post")
    assert r.status_code == 201 and r.json()["replaced"] == 1
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["present"]["images"] == 2 and not any("no uploaded image" in w for w in summ["warnings"])


def test_cameras_uploaded_after_images_warn_about_unnamed_images(client, aw, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "images", [("files", ("img_000.jpg", data.JPEG)), ("files", ("other.jpg", data.JPEG))],
             method="post")
    assert r.status_code == 201 and r.json()["warnings"]
    r = _put(client, aw, sid, "cameras", {"file": ("cameras.xml", data.metashape_xml())})
    assert r.status_code == 200 and any("other.jpg" in w for w in r.json()["warnings"])


def _zip(entries: dict[str, bytes], symlink: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, content in entries.items():
            zf.writestr(name, content)
        if symlink:
            info = zipfile.ZipInfo(symlink)
            info.external_attr = (0o120777 << 16)
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()


def _tar(entries: dict[str, bytes], link: tuple[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for name, content in entries.items():
            ti = tarfile.TarInfo(name)
            ti.size = len(content)
            tf.addfile(ti, io.BytesIO(content))
        if link:
            ti = tarfile.TarInfo(link[0])
            ti.type = tarfile.SYMTYPE
            ti.linkname = link[1]
            tf.addfile(ti)
    return buf.getvalue()


@pytest.mark.parametrize("fmt", ["zip", "tar"])
def test_image_archive(client, aw, ar, new_survey, fmt):
    _, sid = new_survey()
    assert _put(client, aw, sid, "cameras", {"file": ("cameras.xml", data.metashape_xml())}).status_code == 200
    entries = {"images/img_000.jpg": data.JPEG, "images/img_001.jpg": data.JPEG + b"1", "README.txt": b"hi"}
    blob = _zip(entries) if fmt == "zip" else _tar(entries)
    r = _put(client, aw, sid, "images", {"archive": (f"images.{fmt}", blob)}, method="post")
    assert r.status_code == 201, r.text
    assert sorted(f["name"] for f in r.json()["files"]) == ["img_000.jpg", "img_001.jpg"]
    assert r.json()["skipped"] == ["README.txt"]
    assert client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()["present"]["images"] == 2


@pytest.mark.parametrize("fmt,entry,problem", [
    ("zip", "../evil.jpg", ".."), ("zip", "/abs/evil.jpg", "absolute"), ("tar", "a/../../evil.jpg", ".."),
    ("tar", "/evil.jpg", "absolute"),
])
def test_archive_with_path_traversal_is_refused(client, aw, new_survey, app, fmt, entry, problem):
    _, sid = new_survey()
    entries = {"img_000.jpg": data.JPEG, entry: data.JPEG + b"evil"}
    blob = _zip(entries) if fmt == "zip" else _tar(entries)
    before = sorted(p.name for p in app.state.store.blobs.rglob("*") if p.is_file())
    r = _put(client, aw, sid, "images", {"archive": (f"x.{fmt}", blob)}, method="post")
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["file"] == f"x.{fmt}" and problem in d["problem"] and d["element"] == entry
    after = sorted(p.name for p in app.state.store.blobs.rglob("*") if p.is_file())
    assert before == after  # nothing stored


def test_archive_with_links_or_duplicates_is_refused(client, aw, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "images", {"archive": ("x.tar", _tar({"a.jpg": data.JPEG}, link=("b.jpg", "/etc/passwd")))},
             method="post")
    assert r.status_code == 422 and "link" in r.json()["detail"]["problem"]
    r = _put(client, aw, sid, "images", {"archive": ("x.zip", _zip({"a.jpg": data.JPEG}, symlink="b.jpg"))},
             method="post")
    assert r.status_code == 422 and "link" in r.json()["detail"]["problem"]
    r = _put(client, aw, sid, "images", {"archive": ("x.zip", _zip({"a/a.jpg": data.JPEG, "b/a.jpg": data.JPEG}))},
             method="post")
    assert r.status_code == 422 and "duplicate" in r.json()["detail"]["problem"]
    r = _put(client, aw, sid, "images", {"archive": ("x.zip", b"PK\x03\x04garbage")}, method="post")
    assert r.status_code == 422
    r = _put(client, aw, sid, "images", {"archive": ("x.zip", _zip({"a.jpg": data.JPEG})),
                                          "files": ("b.jpg", data.JPEG)}, method="post")
    assert r.status_code == 422


def test_oversize_upload_is_413(client, aw, new_survey, app):
    _, sid = new_survey()
    big = b"\x80" + b"0" * (TEST_MAX_UPLOAD + 10)
    r = _put(client, aw, sid, "checkpoints", {"file": ("model.pt", big)}, params={"kind": "detector"})
    assert r.status_code == 413, r.text
    assert r.json()["detail"]["element"] == "size"
    assert not list(app.state.store.tmp.glob("*.pt"))  # the temporary file is gone


def test_oversize_upload_without_content_length_is_413(client, aw, new_survey):
    _, sid = new_survey()
    boundary = "xyzBOUNDARY"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"m.pt\"\r\n\r\n").encode()

    def body():
        yield head
        for _ in range(TEST_MAX_UPLOAD // 65536 + 2):
            yield b"\x80" * 65536
        yield f"\r\n--{boundary}--\r\n".encode()

    r = client.put(f"{API}/surveys/{sid}/checkpoints", params={"kind": "detector"}, content=body(),
                   headers={**aw, "Content-Type": f"multipart/form-data; boundary={boundary}"})
    assert r.status_code == 413


def test_identical_files_are_stored_once_and_survive_deletes(client, aw, new_survey, app, session_factory):
    from services.store.models import SurveyFile

    _, s1 = new_survey()
    _, s2 = new_survey()
    ck = b"\x80\x02checkpoint-bytes"
    r1 = _put(client, aw, s1, "checkpoints", {"file": ("a.pt", ck)}, params={"kind": "fpointnet"})
    r2 = _put(client, aw, s2, "checkpoints", {"file": ("b.pt", ck)}, params={"kind": "fpointnet"})
    assert r1.status_code == r2.status_code == 200
    sha = r1.json()["files"][0]["sha256"]
    assert sha == r2.json()["files"][0]["sha256"]
    assert len([p for p in app.state.store.blobs.rglob(sha)]) == 1
    assert client.delete(f"{API}/surveys/{s1}", headers=aw).json()["deleted"]
    assert app.state.store.exists(sha)  # still referenced by s2
    assert client.delete(f"{API}/surveys/{s2}", headers=aw).json()["deleted"]
    assert not app.state.store.exists(sha)
    with session_factory() as s:
        assert s.scalar(select(SurveyFile.id).where(SurveyFile.sha256 == sha)) is None


def test_annotations_detections_truth_checkpoints(client, aw, ar, new_survey, session_factory):
    from services.store.models import Detection

    _, sid = new_survey()
    assert _put(client, aw, sid, "mesh", {"file": ("reef.ply", data.PLY_LABELLED)}).status_code == 200
    r = _put(client, aw, sid, "annotations", {"file": ("ann.json", b'{"images": 3}')})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "ann.json"
    r = _put(client, aw, sid, "annotations", {"file": ("ann.json", data.coco_annotations())})
    assert r.status_code == 200 and r.json()["files"][0]["meta"]["n_annotations"] == 1
    assert any("not uploaded" in w for w in r.json()["warnings"])
    r = _put(client, aw, sid, "detections", {"file": ("dets.json", data.coco_results())}, method="post")
    assert r.status_code == 422  # no set name
    r = _put(client, aw, sid, "detections", {"file": ("dets.json", b"[{\"image_id\": 77}]")}, method="post",
             params={"name": "yolo"})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "dets.json"
    r = _put(client, aw, sid, "detections", {"file": ("dets.json", data.coco_results())}, method="post",
             params={"name": "yolo"})
    assert r.status_code == 201, r.text
    assert r.json()["files"][0]["name"] == "yolo"
    with session_factory() as s:
        rows = s.scalars(select(Detection).where(Detection.survey_id == sid).order_by(Detection.id)).all()
        assert [(d.image_name, d.class_name) for d in rows] == [("img_000.jpg", "Acropora palmata"),
                                                               ("img_001.jpg", "Orbicella")]
        assert rows[0].x1 == pytest.approx(60.0)
    # re-upload replaces the set
    r = _put(client, aw, sid, "detections", {"file": ("dets2.json", data.coco_results())}, method="post",
             params={"name": "yolo"})
    assert r.status_code == 201 and r.json()["replaced"] == 1
    with session_factory() as s:
        assert len(s.scalars(select(Detection).where(Detection.survey_id == sid)).all()) == 2
    # truth: lengths checked against the mesh's face count
    r = _put(client, aw, sid, "truth", {"face_colony": ("face_colony.npy", data.npy([0, -1, 0]))})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "face_colony.npy"
    r = _put(client, aw, sid, "truth", {"face_colony": ("face_colony.npy", b"not npy")})
    assert r.status_code == 422
    r = _put(client, aw, sid, "truth", {"face_colony": ("face_colony.npy", data.npy([0, -1])),
                                         "face_labels": ("face_labels.npy", data.npy([1, 0])),
                                         "colonies": ("colonies.json", data.truth_colonies())})
    assert r.status_code == 200, r.text and len(r.json()["files"]) == 3
    r = _put(client, aw, sid, "truth", {"colonies": ("colonies.json", b'[{"id": 1}]')})
    assert r.status_code == 422 and "class_id" in r.json()["detail"]["problem"]
    # checkpoints
    r = _put(client, aw, sid, "checkpoints", {"file": ("det.pt", b"PK\x03\x04zz")}, params={"kind": "detector"})
    assert r.status_code == 200 and r.json()["files"][0]["kind"] == "detector_checkpoint"
    assert _put(client, aw, sid, "checkpoints", {"file": ("det.pt", b"x")}, params={"kind": "other"}).status_code == 422
    assert _put(client, aw, sid, "checkpoints", {"file": ("det.pt", b"")}, params={"kind": "detector"}).status_code == 422
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["detection_sets"] == ["yolo"]
    assert summ["present"]["truth_face_colony"] == 1 and summ["present"]["detector_checkpoint"] == 1
    assert summ["missing"]["train_fpointnet"] == ["cameras"]
    assert set(summ["missing"]["pipeline"]) == {"cameras", "images"}
    files = client.get(f"{API}/surveys/{sid}/files", headers=ar).json()["items"]
    assert {f["kind"] for f in files} >= {"mesh", "annotations", "detections", "truth_colonies"}


def test_summary_says_what_each_job_kind_needs(client, aw, ar, new_survey):
    _, sid = new_survey()
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert set(summ["missing"]["pipeline"]) == {"mesh", "cameras", "images", "detections or detector_checkpoint"}
    assert set(summ["missing"]["train_detector"]) == {"images", "annotations"}
    assert "fpointnet_checkpoint" in summ["missing"]["fpointnet"]
    assert not any(summ["ready"].values())


def test_split_upload_validates_and_replaces(client, aw, ar, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "split", {"file": ("split.json", b'{"train": ["a.jpg"], "test": ["a.jpg"]}')})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "split.json"
    assert "both train and test" in r.json()["detail"]["problem"]
    r = _put(client, aw, sid, "split", {"file": ("split.json", b'{"train": "a.jpg"}')})
    assert r.status_code == 422 and r.json()["detail"]["element"] == "train"
    r = _put(client, aw, sid, "split", {"file": ("split.json", b'not json')})
    assert r.status_code == 422
    r = _put(client, aw, sid, "split", {"file": ("split.json", b'{"train": ["a.jpg"], "test": ["b.jpg"]}')})
    assert r.status_code == 200, r.text
    assert r.json()["files"][0]["meta"] == {"n_train": 1, "n_test": 1}
    assert any("not uploaded" in w for w in r.json()["warnings"])
    assert _put(client, ar, sid, "split", {"file": ("split.json", b'{"test": ["b.jpg"]}')}).status_code == 403
    r = _put(client, aw, sid, "split", {"file": ("s2.json", b'{"test": ["b.jpg"]}')})
    assert r.status_code == 200 and r.json()["replaced"] == 1


def off_mesh_unlabelled(n: int = 4) -> bytes:
    """A PhotoScan-style OFF mesh: an n x n grid of quads split into triangles, no facet labels."""
    verts = [f"{x} {y} 0" for y in range(n + 1) for x in range(n + 1)]
    faces = []
    for y in range(n):
        for x in range(n):
            a = y * (n + 1) + x
            faces += [f"3 {a} {a + 1} {a + n + 2}", f"3 {a} {a + n + 2} {a + n + 1}"]
    return ("OFF\n" + f"{len(verts)} {len(faces)} 0\n" + "\n".join(verts + faces) + "\n").encode()


def test_unlabelled_off_mesh_and_unscaled_metashape_give_model_units(client, aw, ar, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "mesh", {"file": ("model.off", off_mesh_unlabelled())})
    assert r.status_code == 200, r.text
    meta = r.json()["files"][0]["meta"]
    assert meta["has_labels"] is False and meta["n_faces"] == 32
    r = _put(client, aw, sid, "cameras", {"file": ("doc.xml", data.metashape_xml())})
    assert r.status_code == 200, r.text
    assert sum("scale unknown" in w for w in r.json()["warnings"]) == 1
    meta = r.json()["files"][0]["meta"]
    assert meta["metres_per_unit"] is None and meta["sizes"] == {"img_000": [640, 480], "img_001": [640, 480]}
    sv = client.get(f"{API}/surveys/{sid}", headers=ar).json()
    assert sv["units"] == "model" and sv["metres_per_unit"] is None and sv["metres_per_unit_source"] is None
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["units"] == "model" and sum("scale unknown" in w for w in summ["warnings"]) == 1
    assert client.patch(f"{API}/surveys/{sid}", json={"metres_per_unit": 0.25}, headers=aw).json()["units"] == "m"
    # a later camera upload without a scale keeps the user's
    r = _put(client, aw, sid, "cameras", {"file": ("doc.xml", data.metashape_xml())})
    assert r.status_code == 200 and not any("scale unknown" in w for w in r.json()["warnings"])
    sv = client.get(f"{API}/surveys/{sid}", headers=ar).json()
    assert sv["metres_per_unit"] == 0.25 and sv["units"] == "m"


def _survey_with_images(client, aw, new_survey, names=("img_001.jpg", "img_000.jpg")):
    """Cameras img_000/img_001 (640x480) and their images, no annotations: ids by sorted file name."""
    _, sid = new_survey()
    assert _put(client, aw, sid, "cameras", {"file": ("cameras.xml", data.metashape_xml())}).status_code == 200
    r = _put(client, aw, sid, "images", [("files", (n, data.JPEG)) for n in names], method="post")
    assert r.status_code == 201, r.text
    return sid


def _dets(entries) -> bytes:
    return json.dumps(entries).encode()


GOOD = {"image_id": 1, "category_id": 1, "bbox": [10, 10, 20, 20], "score": 0.5}


def test_detections_by_id_without_annotations_resolve_by_sorted_file_names(client, aw, new_survey, session_factory):
    from services.store.models import Detection

    sid = _survey_with_images(client, aw, new_survey)
    entries = [GOOD, {**GOOD, "image_id": 2, "category_id": 2}, {"file_name": "img_001", "category_id": 1, "bbox": [1, 1, 5, 5]},
               {"image_name": "img_000.jpg", "category_id": 3, "bbox": [600, 440, 40, 40]}]
    r = _put(client, aw, sid, "detections", {"file": ("d.json", _dets(entries))}, method="post", params={"name": "x"})
    assert r.status_code == 201, r.text
    with session_factory() as s:
        rows = s.scalars(select(Detection).where(Detection.survey_id == sid).order_by(Detection.id)).all()
    assert [d.image_name for d in rows] == ["img_000.jpg", "img_001.jpg", "img_001.jpg", "img_000.jpg"]
    assert rows[3].score == 1.0 and rows[3].x1 == 640.0


BAD_API = [
    ({**GOOD, "image_id": 3}, "detections[1].image_id", "unknown image id 3"),
    ({"file_name": "ghost.jpg", "category_id": 1, "bbox": [1, 1, 5, 5]}, "detections[1].file_name", "names no image"),
    ({**GOOD, "category_id": 12}, "detections[1].category_id", "not in the survey's vocabulary"),
    ({**GOOD, "bbox": [630, 10, 100, 20]}, "detections[1].bbox", "outside image"),
    ({**GOOD, "score": float("nan")}, "detections[1].score", "non-finite"),
    ({**GOOD, "score": 7}, "detections[1].score", "outside [0, 1]"),
]


@pytest.mark.parametrize("entry,element,problem", BAD_API)
def test_bad_detections_are_refused_naming_entry_and_field(client, aw, new_survey, session_factory, entry, element,
                                                          problem):
    from services.store.models import Detection

    sid = _survey_with_images(client, aw, new_survey)
    r = _put(client, aw, sid, "detections", {"file": ("bad.json", _dets([GOOD, entry]))}, method="post",
             params={"name": "x"})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["file"] == "bad.json" and d["element"] == element and problem in d["problem"]
    with session_factory() as s:  # nothing stored
        assert s.scalars(select(Detection).where(Detection.survey_id == sid)).first() is None


def test_detections_before_any_image_are_refused(client, aw, new_survey):
    _, sid = new_survey()
    r = _put(client, aw, sid, "detections", {"file": ("d.json", _dets([GOOD]))}, method="post", params={"name": "x"})
    assert r.status_code == 422 and "upload the images" in r.json()["detail"]["problem"]


def test_not_ready_when_no_aligned_camera_names_an_uploaded_image(client, aw, ar, new_survey):
    _, sid = new_survey()
    assert _put(client, aw, sid, "mesh", {"file": ("reef.ply", data.PLY_LABELLED)}).status_code == 200
    r = _put(client, aw, sid, "images", [("files", ("DSC_1.jpg", data.JPEG)), ("files", ("DSC_2.jpg", data.JPEG))],
             method="post")
    assert r.status_code == 201
    r = _put(client, aw, sid, "detections", {"file": ("d.json", _dets([{**GOOD, "file_name": "DSC_1.jpg"}]))},
             method="post", params={"name": "yolo"})
    assert r.status_code == 201, r.text
    r = _put(client, aw, sid, "cameras", {"file": ("cameras.xml", data.metashape_xml())})  # img_000, img_001
    assert r.status_code == 200
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["ready"]["pipeline"] is False
    reasons = summ["missing"]["pipeline"]
    assert any("aligned camera naming an uploaded image" in g for g in reasons)
    assert any("detection set 'yolo' names no uploaded image" in g for g in reasons)
    r = client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "pipeline"}, headers=aw)
    assert r.status_code == 422 and "aligned camera" in r.text
    # the images the cameras name arrive: ready once a detection set names them
    r = _put(client, aw, sid, "images", [("files", ("img_000.jpg", data.JPEG))], method="post")
    assert r.status_code == 201
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["missing"]["pipeline"] == ["detection set 'yolo' names no uploaded image with an aligned camera"]
    r = _put(client, aw, sid, "detections", {"file": ("d.json", _dets([{**GOOD, "file_name": "img_000.jpg"}]))},
             method="post", params={"name": "yolo"})
    assert r.status_code == 201
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["ready"]["pipeline"] is True and summ["missing"]["pipeline"] == []


def test_not_ready_when_the_detection_set_names_no_uploaded_image(client, aw, ar, new_survey):
    _, sid = new_survey()
    assert _put(client, aw, sid, "mesh", {"file": ("reef.ply", data.PLY_LABELLED)}).status_code == 200
    assert _put(client, aw, sid, "cameras", {"file": ("c.xml", data.metashape_xml())}).status_code == 200
    assert _put(client, aw, sid, "annotations", {"file": ("a.json", data.coco_annotations())}).status_code == 200
    assert _put(client, aw, sid, "images", [("files", ("img_000.jpg", data.JPEG))], method="post").status_code == 201
    r = _put(client, aw, sid, "detections", {"file": ("d.json", _dets([{**GOOD, "image_id": 2}]))}, method="post",
             params={"name": "only-second"})
    assert r.status_code == 201 and any("not uploaded" in w for w in r.json()["warnings"])
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["missing"]["pipeline"] == ["detection set 'only-second' names no uploaded image with an aligned camera"]
    r = client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "pipeline", "params": {"detections": "only-second"}},
                    headers=aw)
    assert r.status_code == 422 and "only-second" in r.text
    assert _put(client, aw, sid, "images", [("files", ("img_001.jpg", data.JPEG))], method="post").status_code == 201
    assert client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()["ready"]["pipeline"] is True


COLMAP_CAMERAS_TXT = b"# Camera list with one line of data per camera:\n1 PINHOLE 640 480 500 500 320 240\n"
COLMAP_IMAGES_TXT = (b"# Image list with two lines of data per image:\n"
                     b"1 1 0 0 0 0 0 5 1 img_000.jpg\n\n"
                     b"2 1 0 0 0 -0.5 0 5 1 img_001.jpg\n\n")


@pytest.mark.parametrize("fmt,prefix", [("zip", ""), ("zip", "sparse/0/"), ("tar", "sparse/0/"), ("tar", "")])
def test_colmap_text_model_archive_is_accepted(client, aw, ar, new_survey, fmt, prefix):
    _, sid = new_survey()
    entries = {f"{prefix}cameras.txt": COLMAP_CAMERAS_TXT, f"{prefix}images.txt": COLMAP_IMAGES_TXT,
               f"{prefix}points3D.txt": b"# empty\n", "__MACOSX/._cameras.txt": b"junk"}
    blob = _zip(entries) if fmt == "zip" else _tar(entries)
    r = _put(client, aw, sid, "cameras", {"file": (f"model.{fmt}", blob)})
    assert r.status_code == 200, r.text
    f = r.json()["files"][0]
    assert f["original_name"] == f"model.{fmt}" and f["meta"]["format"] == "colmap-archive"
    assert f["meta"]["labels"] == ["img_000", "img_001"] and f["meta"]["sizes"]["img_000"] == [640, 480]
    # the images the model names are accepted, others refused
    assert _put(client, aw, sid, "images", {"files": ("img_001.jpg", data.JPEG)}, method="post").status_code == 201
    assert _put(client, aw, sid, "images", {"files": ("other.jpg", data.JPEG)}, method="post").status_code == 422


def test_colmap_binary_model_archive_matches_the_text_one(client, aw, new_survey, tmp_path):
    from core.io.colmap import read_colmap_model, write_colmap_model

    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "cameras.txt").write_bytes(COLMAP_CAMERAS_TXT)
    (tmp_path / "t" / "images.txt").write_bytes(COLMAP_IMAGES_TXT)
    write_colmap_model(tmp_path / "b", read_colmap_model(tmp_path / "t"), binary=True)
    blob = _zip({f"sparse/0/{n}": (tmp_path / "b" / n).read_bytes() for n in ("cameras.bin", "images.bin")})
    _, sid = new_survey()
    r = _put(client, aw, sid, "cameras", {"file": ("model.zip", blob)})
    assert r.status_code == 200, r.text
    assert r.json()["files"][0]["meta"]["labels"] == ["img_000", "img_001"]


@pytest.mark.parametrize("entries,file,words", [
    ({"sparse/0/cameras.txt": b"1 PINHOLE 640 480 five 500 320 240\n", "sparse/0/images.txt": COLMAP_IMAGES_TXT},
     "model.zip:sparse/0/cameras.txt", ""),
    ({"cameras.txt": COLMAP_CAMERAS_TXT, "images.txt": b"1 1 0 0 0 0 0 5 7 img_000.jpg\n\n"},
     "model.zip:images.txt", ""),
    ({"cameras.txt": COLMAP_CAMERAS_TXT}, "model.zip", "no COLMAP model"),
    ({"a/cameras.txt": COLMAP_CAMERAS_TXT, "a/images.txt": COLMAP_IMAGES_TXT,
      "b/cameras.txt": COLMAP_CAMERAS_TXT, "b/images.txt": COLMAP_IMAGES_TXT}, "model.zip", "several COLMAP models"),
    ({"../cameras.txt": COLMAP_CAMERAS_TXT, "images.txt": COLMAP_IMAGES_TXT}, "model.zip", "'..'"),
])
def test_broken_colmap_archive_is_refused_naming_the_member(client, aw, new_survey, session_factory, entries, file,
                                                            words):
    from services.store.models import SurveyFile

    _, sid = new_survey()
    r = _put(client, aw, sid, "cameras", {"file": ("model.zip", _zip(entries))})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["file"] == file and words in d["problem"], d
    assert "reeflift-colmap-" not in r.text  # no temporary paths
    with session_factory() as s:
        assert s.scalars(select(SurveyFile).where(SurveyFile.survey_id == sid)).first() is None


def test_colmap_archive_with_a_link_is_refused(client, aw, new_survey):
    blob = _tar({"cameras.txt": COLMAP_CAMERAS_TXT}, link=("images.txt", "/etc/passwd"))
    _, sid = new_survey()
    r = _put(client, aw, sid, "cameras", {"file": ("model.tar", blob)})
    assert r.status_code == 422 and "link" in r.json()["detail"]["problem"]


def _api_client(client, token):
    from services.client import Client

    return Client(str(client.base_url), token, transport=client._transport)


def test_client_sends_a_colmap_folder_as_an_archive(client, keys, new_survey, tmp_path):
    model = tmp_path / "proj" / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_bytes(COLMAP_CAMERAS_TXT)
    (model / "images.txt").write_bytes(COLMAP_IMAGES_TXT)
    (model / "points3D.txt").write_bytes(b"")
    _, sid = new_survey()
    with _api_client(client, keys["a_write"]) as c:
        r = c.upload_cameras(sid, tmp_path / "proj")
        assert r["files"][0]["meta"]["format"] == "colmap-archive"
        assert r["files"][0]["meta"]["labels"] == ["img_000", "img_001"]
        with pytest.raises(FileNotFoundError, match="no COLMAP model"):
            c.upload_cameras(sid, tmp_path)

def _stored_images(client, h, sid) -> dict[str, bytes]:
    files = client.get(f"{API}/surveys/{sid}/files", params={"limit": 1000}, headers=h).json()["items"]
    return {f["name"]: client.get(f"{API}/surveys/{sid}/files/{f['id']}/content", headers=h).content
            for f in files if f["kind"] == "images"}


@pytest.mark.parametrize("how", ["files", "zip", "tar"])
def test_truncated_image_is_422_and_the_stored_image_stays(client, aw, ar, new_survey, app, how):
    _, sid = new_survey()
    good = data.jpeg(320, 240)
    r = _put(client, aw, sid, "images", {"files": ("img_000.jpg", good)}, method="post")
    assert r.status_code == 201, r.text
    meta = r.json()["files"][0]["meta"]
    truncated = good[:200]  # the JPEG magic bytes and headers are there; the image is not
    assert truncated.startswith(b"\xff\xd8\xff")
    part = {"files": ("img_000.jpg", truncated)} if how == "files" else \
        {"archive": (f"x.{how}", (_zip if how == "zip" else _tar)({"img_000.jpg": truncated}))}
    r = _put(client, aw, sid, "images", part, method="post")
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["element"] in ("content", "img_000.jpg") and "img_000.jpg" in (d["file"] + d["problem"])
    assert str(app.state.store.root) not in r.text and "/tmp" not in r.text  # the user's file, not the server's
    junk = _put(client, aw, sid, "images", {"files": ("img_000.jpg", b"\xff\xd8\xff" + b"junk" * 50)}, method="post")
    assert junk.status_code == 422 and "img_000.jpg" in junk.json()["detail"]["problem"], junk.text
    assert str(app.state.store.root) not in junk.text and ".jpg'" not in junk.text.replace("img_000.jpg'", "")
    assert _stored_images(client, ar, sid) == {"img_000.jpg": good}
    assert {k: meta.get(k) for k in ("format", "width", "height")} == {"format": "JPEG", "width": 320, "height": 240}
    # a corrupt PNG (bad chunk CRC) is refused too; a good one is kept with its size
    import io as _io

    from PIL import Image

    buf = _io.BytesIO()
    Image.new("RGB", (10, 7), (1, 2, 3)).save(buf, format="PNG")
    png = buf.getvalue()
    broken = png[:40] + bytes([png[40] ^ 0xFF]) + png[41:]
    assert _put(client, aw, sid, "images", {"files": ("p.png", broken)}, method="post").status_code == 422
    r = _put(client, aw, sid, "images", {"files": ("p.png", png)}, method="post")
    assert r.status_code == 201 and r.json()["files"][0]["meta"]["width"] == 10


def _zip_deflated(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, content in entries.items():
            zf.writestr(name, content)
    return buf.getvalue()


def test_archive_expansion_is_limited_413(client, aw, ar, new_survey, app):
    import random

    _, sid = new_survey()
    good = data.JPEG
    assert _put(client, aw, sid, "images", {"files": ("img_000.jpg", good)}, method="post").status_code == 201
    before = sorted(p.name for p in app.state.store.blobs.rglob("*") if p.is_file())
    # a zip bomb: a few hundred bytes that expand a thousandfold (under the upload limit once expanded)
    bomb = _zip_deflated({"img_000.jpg": b"\xff\xd8\xff" + b"\x00" * (TEST_MAX_UPLOAD // 2)})
    assert len(bomb) * 50 < TEST_MAX_UPLOAD // 2
    # an archive under the upload limit whose members expand past it (2:1 compressible, so the ratio is fine)
    rng = random.Random(0)
    hexish = "".join(rng.choice("0123456789abcdef") for _ in range(TEST_MAX_UPLOAD + 50_000)).encode()
    big = _zip_deflated({"img_001.jpg": b"\xff\xd8\xff" + hexish})
    assert len(big) < TEST_MAX_UPLOAD
    tar_big = _tar({"img_001.jpg": b"\xff\xd8\xff" + hexish})
    assert len(tar_big) < TEST_MAX_UPLOAD
    for name, blob, why in (("bomb.zip", bomb, "50 times"), ("big.zip", big, "upload limit"),
                            ("big.tar.gz", tar_big, "upload limit")):
        r = _put(client, aw, sid, "images", {"archive": (name, blob)}, method="post")
        assert r.status_code == 413, (name, r.text)
        d = r.json()["detail"]
        assert d["file"] == name and why in d["problem"], d
    assert _stored_images(client, ar, sid) == {"img_000.jpg": good}
    after = sorted(p.name for p in app.state.store.blobs.rglob("*") if p.is_file())
    assert before == after and not [p for p in app.state.store.tmp.rglob("*") if p.is_file()]
