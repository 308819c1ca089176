"""COLMAP sparse models: hand-written text and binary files, every supported model, writers, bad input."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from core.cameras import Camera, CameraSet, Distortion, Intrinsics, look_at
from core.errors import InputError
from core.io.cameras import load_cameras
from core.io.colmap import (FISHEYE_MODELS, MODELS, qvec_to_rotation, read_colmap_model, rotation_to_qvec,
                            write_colmap_model)

CAMERAS_TXT = """# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
1 SIMPLE_PINHOLE 640 480 500 320 240
2 PINHOLE 640 480 500 510 321 239
3 SIMPLE_RADIAL 640 480 500 320 240 -0.1
4 RADIAL 640 480 500 320 240 -0.1 0.02
5 OPENCV 640 480 500 510 321 239 -0.1 0.02 0.001 -0.002
6 FULL_OPENCV 640 480 500 510 321 239 -0.1 0.02 0.001 -0.002 0.003 0.01 0.002 0.0005
"""

# Rotation of 90 degrees about z: q = (cos 45, 0, 0, sin 45).
H = np.sqrt(0.5)
IMAGES_TXT = f"""# Image list with two lines of data per image:
#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME
#   POINTS2D[] as (X, Y, POINT3D_ID)
1 1 0 0 0 0 0 5 1 a.jpg
10.5 20.25 7 30 40 -1
2 {H} 0 0 {H} 1 2 3 2 b.JPG

3 1 0 0 0 0 0 0 3 left/IMG_0003.png
1 2 -1
4 1 0 0 0 0 0 0 4 c.d.jpg

5 1 0 0 0 0 0 0 5 e

6 1 0 0 0 0 0 0 6 f.tif

"""

EXPECTED = {
    1: Intrinsics(640, 480, 500, 500, 320, 240),
    2: Intrinsics(640, 480, 500, 510, 321, 239),
    3: Intrinsics(640, 480, 500, 500, 320, 240, 0, Distortion(k1=-0.1)),
    4: Intrinsics(640, 480, 500, 500, 320, 240, 0, Distortion(k1=-0.1, k2=0.02)),
    5: Intrinsics(640, 480, 500, 510, 321, 239, 0, Distortion(k1=-0.1, k2=0.02, p1=0.001, p2=-0.002)),
    6: Intrinsics(640, 480, 500, 510, 321, 239, 0,
                  Distortion(k1=-0.1, k2=0.02, k3=0.003, d1=0.01, d2=0.002, d3=0.0005, p1=0.001, p2=-0.002)),
}
LABELS = {1: "a", 2: "b", 3: "left/IMG_0003", 4: "c.d", 5: "e", 6: "f"}


def _text_model(folder, cameras=CAMERAS_TXT, images=IMAGES_TXT):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(cameras)
    (folder / "images.txt").write_text(images)
    return folder


def _binary_model(folder, camera_rows=None, image_rows=None):
    """Binary files written by hand with struct, following COLMAP's documented layout."""
    folder.mkdir(parents=True, exist_ok=True)
    if camera_rows is None:
        camera_rows = []
        for line in CAMERAS_TXT.splitlines():
            if line and not line.startswith("#"):
                t = line.split()
                camera_rows.append((int(t[0]), MODELS[t[1]][0], int(t[2]), int(t[3]), [float(v) for v in t[4:]]))
    if image_rows is None:
        image_rows = [(1, [1, 0, 0, 0], [0, 0, 5], 1, "a.jpg", [(10.5, 20.25, 7), (30, 40, -1)]),
                      (2, [H, 0, 0, H], [1, 2, 3], 2, "b.JPG", [])]
        image_rows += [(i, [1, 0, 0, 0], [0, 0, 0], i, n, [(1, 2, -1)] * (i - 2))
                       for i, n in [(3, "left/IMG_0003.png"), (4, "c.d.jpg"), (5, "e"), (6, "f.tif")]]
    with open(folder / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(camera_rows)))
        for cid, mid, w, h, params in camera_rows:
            f.write(struct.pack("<iiQQ", cid, mid, w, h) + struct.pack(f"<{len(params)}d", *params))
    with open(folder / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(image_rows)))
        for iid, q, t, cid, name, pts in image_rows:
            f.write(struct.pack("<i4d3di", iid, *q, *t, cid) + name.encode() + b"\0")
            f.write(struct.pack("<Q", len(pts)))
            for x, y, pid in pts:
                f.write(struct.pack("<ddq", x, y, pid))
    return folder


def _check_model(cs):
    assert len(cs) == 6 and cs.unaligned == [] and cs.disabled == []
    for cid, label in LABELS.items():
        assert cs[label].intrinsics == EXPECTED[cid], label
        assert cs[label].sensor == str(cid)
    # World-to-camera q, t: camera centre -R^T t; rotation about z by 90 degrees.
    b = cs["b"]
    r = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(b.rotation, r.T, atol=1e-15)
    np.testing.assert_allclose(b.center, -r.T @ [1, 2, 3], atol=1e-15)
    np.testing.assert_allclose(cs["a"].center, [0, 0, -5])
    # A point 5 units in front of camera a on its axis lands on the principal point.
    np.testing.assert_allclose(cs["a"].project(np.array([[0.0, 0.0, 0.0]])), [[320.0, 240.0]])
    assert cs.find("IMG_0003.png") is None and cs.find("left/IMG_0003") is cs["left/IMG_0003"]
    assert cs.find("b.JPG") is cs["b"]
    assert cs.sensors["6"]["model"] == "FULL_OPENCV" and cs.sensors["1"]["cameras"] == 1


def test_text_model(tmp_path):
    cs = read_colmap_model(_text_model(tmp_path / "m"))
    assert cs.format == "colmap-text"
    _check_model(cs)


def test_binary_model(tmp_path):
    cs = read_colmap_model(_binary_model(tmp_path / "m"))
    assert cs.format == "colmap-binary"
    _check_model(cs)


@pytest.mark.parametrize("sub", ["", "sparse/0", "sparse"])
def test_model_folder_layouts_and_dispatch(tmp_path, sub):
    model = _text_model(tmp_path / "project" / sub if sub else tmp_path / "project")
    _check_model(load_cameras(tmp_path / "project"))
    _check_model(load_cameras(model / "images.txt"))  # one of the model's files names the model


def _cameras() -> list[Camera]:
    intrs = [
        Intrinsics(640, 480, 500.0, 500.0, 320.5, 240.25),
        Intrinsics(640, 480, 500.0, 501.5, 320.5, 240.25),
        Intrinsics(800, 600, 700.0, 700.0, 400.0, 300.0, 0.0, Distortion(k1=-0.2)),
        Intrinsics(800, 600, 700.0, 700.0, 400.0, 300.0, 0.0, Distortion(k1=-0.2, k2=0.05)),
        Intrinsics(800, 600, 700.0, 690.0, 401.0, 299.0, 0.0, Distortion(k1=-0.2, k2=0.05, p1=1e-3, p2=-2e-3)),
        Intrinsics(800, 600, 700.0, 690.0, 401.0, 299.0, 0.0,
                   Distortion(k1=-0.2, k2=0.05, k3=0.01, d1=0.02, d2=-0.01, d3=0.001, p1=1e-3, p2=-2e-3)),
    ]
    cams = []
    for i in range(12):
        eye = np.array([np.cos(i) * 10, np.sin(i) * 10, 3.0 + i]) + [4.5e5, 8.1e6, 0]
        cams.append(Camera(f"IMG_{i:04d}", intrs[i % 6], look_at(eye, [4.5e5, 8.1e6, 0], up=[0, 1, 0])))
    # Rotations near 180 degrees exercise the quaternion conversion's other branches.
    for k, axis in enumerate(np.eye(3)):
        pose = np.eye(4)
        pose[:3, :3] = 2 * np.outer(axis, axis) - np.eye(3)
        pose[:3, 3] = [k, 1, 2]
        cams.append(Camera(f"flip{k}", intrs[0], pose))
    return cams


@pytest.mark.parametrize("binary", [False, True])
def test_write_read_round_trip(tmp_path, binary):
    cams = _cameras()
    write_colmap_model(tmp_path / "m", cams, binary=binary)
    back = load_cameras(tmp_path / "m")
    assert back.format == ("colmap-binary" if binary else "colmap-text") and len(back) == len(cams)
    models = {s["model"] for s in back.sensors.values()}
    assert models == set(MODELS) - set(FISHEYE_MODELS), "the simplest model for each intrinsics"
    for cam in cams:
        got = back[cam.label]
        assert got.intrinsics == cam.intrinsics
        scale = max(1.0, np.abs(cam.pose).max())
        np.testing.assert_allclose(got.pose, cam.pose, rtol=0, atol=1e-9 * scale)


@pytest.mark.parametrize("model", ["OPENCV", "FULL_OPENCV"])
def test_writer_forced_model(tmp_path, model):
    cams = [Camera("x", Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, 0.0, Distortion(k1=0.1)), np.eye(4))]
    write_colmap_model(tmp_path / "m", cams, model=model)
    assert model in (tmp_path / "m" / "cameras.txt").read_text()
    assert load_cameras(tmp_path / "m")["x"].intrinsics == cams[0].intrinsics


def test_writer_refuses_what_colmap_cannot_hold(tmp_path):
    skewed = Camera("s", Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, 0.5), np.eye(4))
    with pytest.raises(InputError, match="skew"):
        write_colmap_model(tmp_path / "m", [skewed])
    radial = Camera("r", Intrinsics(64, 48, 50.0, 51.0, 32.0, 24.0, 0.0, Distortion(k1=0.1)), np.eye(4))
    with pytest.raises(InputError, match="RADIAL cannot hold"):
        write_colmap_model(tmp_path / "m", [radial], model="RADIAL")


def test_quaternion_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        r = qvec_to_rotation(q)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(rotation_to_qvec(r), q, atol=1e-12)


# -- bad input -------------------------------------------------------------------------------------------
def test_unsupported_model_is_named(tmp_path):
    m = _text_model(tmp_path / "t", cameras="1 FOV 640 480 500 500 320 240 0.9\n",
                    images="1 1 0 0 0 0 0 0 1 a.jpg\n\n")
    with pytest.raises(InputError) as exc:
        read_colmap_model(m)
    assert "FOV" in exc.value.problem and exc.value.element == "line 1: camera[id=1]"
    assert exc.value.source == str(m / "cameras.txt")
    b = _binary_model(tmp_path / "b", camera_rows=[(1, 7, 640, 480, [500, 500, 320, 240, 0.9])])
    with pytest.raises(InputError) as exc:
        read_colmap_model(b)
    assert "FOV" in exc.value.problem and exc.value.source == str(b / "cameras.bin")


TEXT_BAD = {
    "wrong parameter count": ("cameras", "1 PINHOLE 640 480 500 500 320\n", "line 1: camera[id=1]",
                              "PINHOLE takes 4 parameters, found 3"),
    "parameter not a number": ("cameras", "1 PINHOLE 640 480 500 500 abc 240\n", "line 1: camera[id=1]",
                               "expected numbers"),
    "missing camera": ("images", "1 1 0 0 0 0 0 0 9 a.jpg\n\n", "image[id=1,name=a.jpg]/camera_id",
                       "missing camera 9"),
    "nan in pose": ("images", "1 nan 0 0 0 0 0 0 1 a.jpg\n\n", "image[id=1,name=a.jpg]/pose", "NaN"),
    "zero quaternion": ("images", "1 0 0 0 0 0 0 0 1 a.jpg\n\n", "image[id=1,name=a.jpg]/qvec", "zero"),
    "short image line": ("images", "1 1 0 0 0 0 0 0 1\n\n", "line 1: image", "found 9 fields"),
    "duplicate label": ("images", "1 1 0 0 0 0 0 0 1 a.jpg\n\n2 1 0 0 0 0 0 0 1 a.png\n\n",
                        "image[id=2,name=a.png]", "duplicate"),
}


@pytest.mark.parametrize("case", sorted(TEXT_BAD))
def test_text_bad_input(tmp_path, case):
    which, text, element, problem = TEXT_BAD[case]
    cams = text if which == "cameras" else "1 PINHOLE 640 480 500 500 320 240\n"
    imgs = text if which == "images" else "1 1 0 0 0 0 0 0 1 a.jpg\n\n"
    m = _text_model(tmp_path / "m", cams, imgs)
    with pytest.raises(InputError) as exc:
        load_cameras(m)
    err = exc.value
    assert err.source == str(m / f"{which}.txt") and str(m / f"{which}.txt") in str(err)
    assert err.element == element, str(err)
    assert problem in err.problem, str(err)


@pytest.mark.parametrize("which", ["cameras.bin", "images.bin"])
def test_truncated_binary(tmp_path, which):
    m = _binary_model(tmp_path / "m")
    data = (m / which).read_bytes()
    for cut in (4, len(data) // 2, len(data) - 1):
        (m / which).write_bytes(data[:cut])
        with pytest.raises(InputError) as exc:
            load_cameras(m)
        assert exc.value.source == str(m / which) and "truncated" in exc.value.problem, str(exc.value)
    (m / which).write_bytes(data + b"\0\0")
    with pytest.raises(InputError, match="bytes after"):
        load_cameras(m)


def test_folder_without_model_and_missing_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError) as exc:
        load_cameras(tmp_path / "empty")
    assert "no COLMAP model" in str(exc.value) and str(tmp_path / "empty") in str(exc.value)
    with pytest.raises(InputError, match="not found"):
        read_colmap_model(tmp_path / "nowhere")
    with pytest.raises(InputError, match="not found"):
        load_cameras(tmp_path / "nowhere")


def test_camera_set_input_to_writer(tmp_path):
    cs = CameraSet(_cameras()[:3])
    write_colmap_model(tmp_path / "m", cs, binary=True, image_ext=".png")
    back = read_colmap_model(tmp_path / "m")
    assert sorted(back) == sorted(cs) and back.find("IMG_0001.png") is back["IMG_0001"]
