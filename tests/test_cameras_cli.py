"""`reeflift cameras info FILE [--json]`."""
from __future__ import annotations

import json

import numpy as np


from core.cameras import Camera, CameraSet, Distortion, Intrinsics, look_at
from core.io.colmap import write_colmap_model
from core.io.metashape import write_metashape_xml
from reeflift.cli import main


def _camera_set(n_unaligned: int = 3) -> CameraSet:
    a = Intrinsics(4000, 3000, 3000.0, 3000.0, 2000.0, 1500.0, 0.0, Distortion(k1=-0.1, p1=0.001))
    b = Intrinsics(1920, 1080, 1500.0, 1500.0, 960.0, 540.0)
    cams = [Camera(f"IMG_{i:04d}", a if i < 4 else b, look_at([i, 0, 10], [0, 0, 0]), "a" if i < 4 else "b")
            for i in range(6)]
    return CameraSet(cams, unaligned=[f"U{i:03d}" for i in range(n_unaligned)], disabled=["D1"],
                     sensors={"a": {"label": "GoPro"}, "b": {"label": "Sony"}})


def test_info_metashape(tmp_path, capsys):
    path = tmp_path / "cameras.xml"
    write_metashape_xml(path, _camera_set(), version="2.0.0")
    assert main(["cameras", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "metashape 2.0.0" in out
    assert "6 aligned, 3 unaligned, 1 disabled" in out
    assert "unaligned: U000, U001, U002" in out and "disabled:  D1" in out
    # Sensor counts include the unaligned and disabled cameras (the writer puts them on sensor 0).
    assert "GoPro (frame), 8 camera(s), 4000x3000 px" in out and "Sony (frame), 2 camera(s)" in out
    assert "distortion: k1=-0.1, p1=0.001" in out and "distortion: none" in out
    assert "image sizes: 4000x3000 (4 cameras), 1920x1080 (2 cameras)" in out


def test_info_json_and_long_lists_truncated(tmp_path, capsys):
    path = tmp_path / "cameras.xml"
    write_metashape_xml(path, _camera_set(n_unaligned=50))
    assert main(["cameras", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "U019, ... and 30 more" in out and "U020" not in out
    assert main(["cameras", "info", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["format"] == "metashape" and data["version"] == "1.4.0"
    assert data["counts"] == {"aligned": 6, "unaligned": 50, "disabled": 1}
    assert len(data["unaligned"]) == 50 and data["disabled"] == ["D1"]
    assert {s["label"] for s in data["sensors"]} == {"GoPro", "Sony"}
    assert data["image_sizes"] == {"4000x3000": 4, "1920x1080": 2}


def test_info_colmap_folder(tmp_path, capsys):
    write_colmap_model(tmp_path / "sparse" / "0", list(_camera_set().values()), binary=True)
    assert main(["cameras", "info", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "colmap-binary" in out and "6 aligned, 0 unaligned, 0 disabled" in out
    assert "model: SIMPLE_PINHOLE" in out and "model: OPENCV" in out


def test_info_bad_input_reports_file_and_element(tmp_path, capsys):
    path = tmp_path / "bad.xml"
    path.write_text('<document version="1.4.0"><chunk><cameras><camera id="0" label="A" sensor_id="0">')
    assert main(["cameras", "info", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "xml" in err and "not well-formed" in err
    assert main(["cameras", "info", str(tmp_path / "missing.xml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_info_names_fisheye_projection_and_rolling_shutter(tmp_path, capsys):
    from core.cameras import RollingShutter

    fish = Intrinsics(2704, 2028, 900.0, 900.0, 1352.0, 1014.0, 0.0, Distortion(k1=0.03), "equisolid")
    cams = [Camera("G1", fish, look_at([0, 0, 5], [0, 0, 0]), "f",
                   RollingShutter(np.eye(3), np.array([0.01, 0.0, 0.0])))]
    path = tmp_path / "cameras.xml"
    write_metashape_xml(path, cams, version="2.1.0")
    assert main(["cameras", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "(equisolid_fisheye), 1 camera(s)" in out and "projection: equisolid fisheye" in out
    assert "rolling shutter: on" in out
