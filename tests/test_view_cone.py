"""The view cone is conservative (every point a camera images lies in it, under strong distortion,
fisheye lenses and a rolling shutter), and consensus's `seen_views` gives the same matrix with and
without the cone prefilter (a hand-built scene with distorted, rolling-shutter and fisheye cameras, and
the `tiny` survey)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.cameras import Camera, Distortion, Intrinsics, RollingShutter, look_at
from core.cameras.view_cone import intrinsics_half_angle, may_image_spheres, view_cone
from core.lifting.consensus import seen_views
from core.raycast import RayCaster
from core.survey import load_survey
from test_lifting_helpers import grid_mesh

GOPRO = Intrinsics(640, 360, 320, 320, 321.5, 178.0, 0.0, Distortion(k1=-0.25, k2=0.08, k3=-0.004, p1=6e-4, p2=-4e-4))
PINHOLE = Intrinsics(400, 300, 380, 380, 200, 150)
FISHEYE = Intrinsics(500, 500, 160, 160, 250, 250, 0.0, Distortion(k1=0.02, k2=-0.003), projection="equidistant")
FAST = RollingShutter(Rotation.from_rotvec([0.05, 0.0, 0.03]).as_matrix(), np.array([0.3, 0.2, 0.0]))


def _cameras() -> list[Camera]:
    out = []
    for k, intr in enumerate((GOPRO, PINHOLE, FISHEYE)):
        for j, (eye, target) in enumerate((([2.0, 2.0, 1.5], [2.3, 2.1, 0.0]), ([0.5, 3.5, 1.0], [1.5, 2.5, 0.0]),
                                           ([6.0, 2.0, 1.2], [4.0, 2.0, 0.0]))):
            for rs in (None, FAST):
                out.append(Camera(f"c{k}{j}{rs is not None:d}", intr, look_at(eye, target, up=[0, 1, 0]),
                                  rolling_shutter=rs))
    return out


def test_every_imaged_point_lies_in_the_cone():
    rng = np.random.default_rng(3)
    for cam in _cameras():
        pts = cam.center + rng.normal(0.0, 1.0, (40000, 3)) * np.array([3.0, 3.0, 1.5])
        imaged = cam.in_image(cam.project(pts))
        assert imaged.sum() > 500, cam.label  # the test has points to check
        may = may_image_spheres(view_cone(cam), pts, np.zeros(len(pts)))
        assert not (imaged & ~may).any(), cam.label
        assert (~may).sum() > 0.2 * len(pts) or cam.intrinsics is FISHEYE, cam.label  # it does prune


def test_the_cone_widens_for_a_sphere_and_a_rolling_shutter():
    cam = Camera("c", GOPRO, look_at([0, 0, 2.0], [0, 0, 0], up=[0, 1, 0]))
    a = intrinsics_half_angle(GOPRO)
    assert 0.5 < a < 1.4  # about 67 degrees off-axis in the image's corners, not the lens's whole field
    side = np.array([[2.0 * np.tan(a + 0.05), 0.0, 0.0]])  # 0.05 rad outside the cone, 2 m down
    assert not may_image_spheres(view_cone(cam), side, np.zeros(1))[0]
    assert may_image_spheres(view_cone(cam), side, np.array([0.3]))[0]
    moving = Camera("c", GOPRO, cam.pose, rolling_shutter=FAST)
    assert view_cone(moving).half_angle > view_cone(cam).half_angle and view_cone(moving).travel > 0.3


def _face_sets(mesh) -> list[np.ndarray]:
    col = mesh.face_properties["colony"]
    sets = [np.flatnonzero(col == k) for k in range(col.max() + 1)]
    return sets + [np.zeros(0, np.int64), np.flatnonzero(col < 0)[::97]]  # an empty set and a scattered one


def test_seen_views_is_the_same_with_the_prefilter_on_a_hand_built_scene():
    blobs = [(x, y, 0.25, 0.2, 1) for x in np.linspace(0.3, 5.7, 7) for y in np.linspace(0.3, 3.7, 5)]
    mesh = grid_mesh(120, 6.0, blobs)
    caster = RayCaster(mesh)
    cams = {k + 1: c for k, c in enumerate(_cameras())}
    ids = np.array(sorted(cams) + [999])  # an image without a camera
    sets = _face_sets(mesh)
    for frac in (0.5, 0.0):
        want = seen_views(caster, cams, ids, sets, frac=frac, prefilter=False).toarray()
        got = seen_views(caster, cams, ids, sets, frac=frac).toarray()
        assert want.sum() > 20 and (~want).sum() > 20
        np.testing.assert_array_equal(got, want)


def test_seen_views_is_the_same_with_the_prefilter_on_tiny(tiny_dir):
    s = load_survey(tiny_dir)
    col = np.load(tiny_dir / "truth" / "face_colony.npy")
    sets = [np.flatnonzero(col == k) for k in np.unique(col[col >= 0])]
    cams = {i: s.camera(i) for i in s.image_ids()}
    ids = np.array(sorted(cams))
    want = seen_views(s.caster, cams, ids, sets, prefilter=False).toarray()
    got = seen_views(s.caster, cams, ids, sets).toarray()
    assert want.sum() > 10
    np.testing.assert_array_equal(got, want)


# Tangential and thin-prism terms that fold the image where `max_valid_r2`'s radial scan does not see it:
# the border's rays reach 0.97 rad off the axis, yet rays at 1.06 rad land inside the image.
FOLDED = Intrinsics(640, 480, 300, 300, 320, 240, 0.0, Distortion(k1=0.262, k2=-0.07, p1=0.091, p2=0.07, sx1=-0.171))


def test_a_fold_past_the_border_widens_the_cone_to_the_field_of_view():
    rng = np.random.default_rng(5)
    th, ph = rng.uniform(0.0, 0.5 * np.pi * 0.999, 200000), rng.uniform(0.0, 2.0 * np.pi, 200000)
    rays = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    imaged = Camera("c", FOLDED, np.eye(4)).in_image(FOLDED.project(rays))
    x, y = FOLDED.undistort_pixels(np.array([[0.0, 0.0], [640.0, 0.0], [0.0, 480.0], [640.0, 480.0]]))
    assert np.isfinite(x).all() and th[imaged].max() > np.arctan(np.hypot(x, y)).max() + 0.05  # a real fold
    cone = view_cone(Camera("c", FOLDED, np.eye(4)))
    assert th[imaged].max() <= cone.half_angle
    assert not (imaged & ~may_image_spheres(cone, rays, np.zeros(len(rays)))).any()
