"""reeflift camera JSON: hand-written file, round trip, bad input."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from core.cameras import Camera, CameraSet, Distortion, FileReference, Intrinsics, look_at
from core.errors import InputError
from core.io.camjson import read_camera_json, write_camera_json
from core.io.cameras import load_cameras

POSE = look_at([1.0, 2.0, 10.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
DOC = {
    "format": "reeflift-cameras",
    "version": 1,
    "sensors": {
        "gopro": {"width": 4000, "height": 3000, "fx": 3000.5, "fy": 2999.0, "cx": 2001.0, "cy": 1499.5,
                  "skew": 0.25, "distortion": {"k1": -0.1, "k2": 0.02, "k4": 1e-4, "d1": 0.01, "p1": 0.001,
                                               "p3": 0.02}},
        "pin": {"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240},
    },
    "cameras": [
        {"label": "IMG_0001", "sensor": "gopro", "pose": POSE.tolist(), "enabled": True},
        {"label": "IMG_0002", "sensor": "pin", "pose": np.eye(4).ravel().tolist()},
        {"label": "IMG_0003", "sensor": "pin", "pose": POSE.tolist(), "enabled": False},
    ],
    "unaligned": ["IMG_0004"],
}


def _write(tmp_path, doc, name="cams.json"):
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def test_read_hand_written(tmp_path):
    cs = load_cameras(_write(tmp_path, DOC))
    assert cs.format == "reeflift-cameras" and cs.format_version == "1"
    assert sorted(cs) == ["IMG_0001", "IMG_0002"]
    assert cs.disabled == ["IMG_0003"] and cs.unaligned == ["IMG_0004"] and cs.up is None
    intr = cs["IMG_0001"].intrinsics
    assert intr == Intrinsics(4000, 3000, 3000.5, 2999.0, 2001.0, 1499.5, 0.25,
                              Distortion(k1=-0.1, k2=0.02, k4=1e-4, d1=0.01, p1=0.001, p3=0.02))
    np.testing.assert_array_equal(cs["IMG_0001"].pose, POSE)
    np.testing.assert_array_equal(cs["IMG_0002"].pose, np.eye(4))  # flat 16 numbers accepted
    assert cs["IMG_0002"].sensor == "pin" and cs.sensors["gopro"]["cameras"] == 1
    assert cs.sensors["gopro"]["distortion"] == {"k1": -0.1, "k2": 0.02, "k4": 1e-4, "d1": 0.01, "p1": 0.001,
                                                 "p3": 0.02}


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(5)
    intr = Intrinsics(1920, 1080, 1500.123456789, 1499.9, 961.3, 538.7, -0.3,
                      Distortion(*rng.uniform(-0.01, 0.01, 11)))
    cams = [Camera(f"c{i}", intr, look_at(rng.uniform(-1e5, 1e5, 3), [0, 0, 0]), "s") for i in range(6)]
    cs = CameraSet(cams, unaligned=["u"], disabled=["d"], reference=FileReference(up=[0, 0, 1]),
                   sensors={"s": {"label": "Sensor S"}})
    path = tmp_path / "rt.json"
    write_camera_json(path, cs)
    back = read_camera_json(path)
    assert sorted(back) == sorted(cs) and back.unaligned == ["u"] and back.disabled == ["d"]
    np.testing.assert_array_equal(back.up, [0, 0, 1])
    assert back.sensors["s"]["label"] == "Sensor S"
    for cam in cams:
        assert back[cam.label].intrinsics == cam.intrinsics
        np.testing.assert_array_equal(back[cam.label].pose, cam.pose)
    # A plain list works too and splits sensors whose intrinsics differ.
    other = Camera("x", Intrinsics(10, 10, 5.0, 5.0, 5.0, 5.0), np.eye(4), "s")
    write_camera_json(path, cams[:2] + [other])
    back = read_camera_json(path)
    assert back["x"].intrinsics == other.intrinsics and back["c0"].intrinsics == intr
    assert len(back.sensors) == 2


def _mutate(path_to_value, value):
    doc = copy.deepcopy(DOC)
    *head, last = path_to_value
    node = doc
    for key in head:
        node = node[key]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return doc


NAN_POSE = POSE.tolist()
NAN_POSE[1][3] = float("nan")
BAD = {
    "missing sensor": (("cameras", 0, "sensor"), "nope", "cameras[0,label=IMG_0001]/sensor", "missing sensor"),
    "nan in pose": (("cameras", 0, "pose"), NAN_POSE, "cameras[0,label=IMG_0001]/pose", "NaN"),
    "pose 15 numbers": (("cameras", 1, "pose"), [0.0] * 15, "cameras[1,label=IMG_0002]/pose", "4x4"),
    "pose not a rotation": (("cameras", 1, "pose"), (2 * np.eye(4)).tolist(), "cameras[1,label=IMG_0002]/pose",
                            "last row"),
    "scaled rotation": (("cameras", 1, "pose"), np.diag([2.0, 2, 2, 1]).tolist(),
                        "cameras[1,label=IMG_0002]/pose", "not a rotation"),
    "missing fx": (("sensors", "pin", "fx"), KeyError, "sensors[pin]/fx", "missing"),
    "fx a string": (("sensors", "pin", "fx"), "500", "sensors[pin]/fx", "expected a number"),
    "unknown term": (("sensors", "pin", "distortion"), {"k9": 1.0}, "sensors[pin]/distortion", "unknown terms"),
    "bad width": (("sensors", "pin", "width"), 640.5, "sensors[pin]/width", "positive integer"),
    "wrong format": (("format",), "something", "format", "not a reeflift camera file"),
    "wrong version": (("version",), 7, "version", "unsupported version"),
    "missing label": (("cameras", 1, "label"), KeyError, "cameras[1]/label", "missing"),
    "missing pose": (("cameras", 1, "pose"), KeyError, "cameras[1,label=IMG_0002]/pose", "missing"),
    "duplicate label": (("cameras", 1, "label"), "IMG_0001", "cameras[1,label=IMG_0001]", "duplicate"),
    "bad up": (("up",), [0, 0], "up", "three finite numbers"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_names_file_and_element(tmp_path, case):
    where, value, element, problem = BAD[case]
    path = _write(tmp_path, _mutate(where, value))
    with pytest.raises(InputError) as exc:
        load_cameras(path)
    err = exc.value
    assert err.source == str(path) and str(path) in str(err)
    assert err.element == element, str(err)
    assert problem in err.problem, str(err)


def test_truncated_json_and_missing_file(tmp_path):
    text = json.dumps(DOC)
    path = tmp_path / "cut.json"
    path.write_text(text[: len(text) // 2])
    with pytest.raises(InputError) as exc:
        load_cameras(path)
    assert "invalid JSON" in exc.value.problem and exc.value.element.startswith("line 1 column")
    with pytest.raises(InputError, match="not found"):
        read_camera_json(tmp_path / "none.json")
