"""RayCaster: hits on hand-built scenes, large-coordinate accuracy, visibility, camera renders."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from core.cameras import Camera, Distortion, Intrinsics, look_at
from core.mesh import Mesh
from core import raycast
from core.raycast import RayCaster


def plane(size=10.0, n=50, offset=(0.0, 0.0, 0.0), z=0.0) -> Mesh:
    xs, ys = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, z)], axis=1) + np.asarray(offset)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return Mesh(v, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]))


def wavy(offset, n=200, size=10.0) -> Mesh:
    m = plane(size, n, offset)
    v = m.vertices.copy()
    local = v - np.asarray(offset)
    v[:, 2] += 0.3 * np.sin(local[:, 0] * 1.7) * np.cos(local[:, 1] * 1.3)
    return Mesh(v, m.faces)


def test_vertical_rays_hit_plane_at_known_points():
    rc = RayCaster(plane(z=2.0))
    o = np.array([[1.0, 1.0, 5.0], [3.3, 7.1, 5.0], [20.0, 20.0, 5.0], [1.0, 1.0, 1.0]])
    d = np.array([[0, 0, -1.0], [0, 0, -1.0], [0, 0, -1.0], [0, 0, -1.0]])
    hits = rc.cast(o, d)
    assert hits.hit.tolist() == [True, True, False, False]  # last one starts below the plane
    assert np.allclose(hits.points[:2], [[1, 1, 2], [3.3, 7.1, 2]], atol=1e-6)
    assert np.allclose(hits.distances[:2], 3.0, atol=1e-6)
    assert hits.face_ids[2] == -1 and np.isinf(hits.distances[2]) and np.isnan(hits.points[2]).all()


def test_nan_directions_miss_instead_of_failing():
    rc = RayCaster(plane())
    hits = rc.cast(np.array([[1.0, 1.0, 5.0]] * 2), np.array([[0, 0, -1.0], [np.nan, 0, 0]]))
    assert hits.hit.tolist() == [True, False]


def _exact_hits(mesh: Mesh, origins: np.ndarray, dirs: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
    """Second implementation: float64 ray-plane intersection with the reported face (Moller-Trumbore's t)."""
    tri = mesh.triangles[face_ids]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pvec = np.cross(dirs, e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    tvec = origins - tri[:, 0]
    qvec = np.cross(tvec, e1)
    t = np.einsum("ij,ij->i", e2, qvec) / det
    return origins + dirs * t[:, None]


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (5e5, 8e6, 0.0)])
def test_hit_error_below_a_millimetre_at_utm_offsets(offset):
    mesh = wavy(offset)
    rc = RayCaster(mesh)
    rng = np.random.default_rng(1)
    base = np.asarray(offset)
    o = base + np.column_stack([rng.uniform(2, 8, 5000), rng.uniform(2, 8, 5000), np.full(5000, 2.5)])
    d = np.column_stack([rng.normal(0, 0.2, 5000), rng.normal(0, 0.2, 5000), -np.ones(5000)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = rc.cast(o, d)
    assert hits.hit.all()
    exact = _exact_hits(mesh, o, d, hits.face_ids)
    err = np.linalg.norm(hits.points - exact, axis=1)
    assert err.max() < 1e-3


def test_raw_float32_open3d_is_worse_at_utm_offsets():
    """The reason for the local origin: casting the raw float32 mesh moves hits by centimetres."""
    offset = (5e5, 8e6, 0.0)
    mesh = wavy(offset)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    rng = np.random.default_rng(2)
    o = np.asarray(offset) + np.column_stack([rng.uniform(2, 8, 2000), rng.uniform(2, 8, 2000), np.full(2000, 2.5)])
    d = np.tile([0.0, 0.0, -1.0], (2000, 1))
    ans = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))
    raw = o + d * ans["t_hit"].numpy()[:, None]
    ours = RayCaster(mesh).cast(o, d).points
    assert np.median(np.linalg.norm(raw - ours, axis=1)) > 5e-3


def test_visible_respects_occlusion_and_image_bounds():
    floor = plane(10, 30)
    roof = plane(2, 4, offset=(4.0, 4.0, 1.0))  # a small square 1 m above the floor
    mesh = Mesh(np.vstack([floor.vertices, roof.vertices]), np.vstack([floor.faces, roof.faces + floor.n_vertices]))
    rc = RayCaster(mesh)
    cam = Camera("c", Intrinsics(400, 300, 300, 300, 200, 150), look_at([5, 5, 4], [5, 5, 0], up=[0, 1, 0]))
    pts = np.array([
        [5.0, 5.0, 0.0],   # under the roof: occluded
        [5.0, 5.0, 1.0],   # on the roof: visible
        [2.5, 5.0, 0.0],   # floor, in view
        [5.0, 5.0, 5.0],   # behind the camera
        [-50.0, 5.0, 0.0],  # outside the image
    ])
    assert rc.visible(cam, pts).tolist() == [False, True, True, False, False]


def test_render_face_ids_matches_per_pixel_rays_with_distortion():
    mesh = wavy((0.0, 0.0, 0.0), n=60)
    rc = RayCaster(mesh)
    intr = Intrinsics(160, 90, 120, 118, 80.3, 44.8, 0.2, Distortion(k1=-0.25, k2=0.07, p1=0.001, p2=-0.002))
    cam = Camera("c", intr, look_at([5, 5, 3], [5.5, 5, 0], up=[0, 1, 0]))
    ids = rc.render_face_ids(cam, step=1)
    assert ids.shape == (90, 160)
    o, d = cam.pixel_rays(cam.pixel_grid(1))
    assert np.array_equal(rc.cast(o, d).face_ids.reshape(90, 160), ids)
    # every hit point projects back into its own pixel
    hits = rc.cast(o, d)
    back = cam.project(hits.points)
    assert np.nanmax(np.abs(back - cam.pixel_grid(1))) < 1e-3


def test_distances_are_metric_for_non_unit_directions():
    rc = RayCaster(plane(z=2.0))
    hits = rc.cast(np.array([1.0, 1.0, 5.0]), np.array([[0, 0, -2.0], [0.0, 0.0, 0.0]]))
    assert np.allclose(hits.distances[0], 3.0, atol=1e-6)
    assert np.allclose(hits.points[0], [1, 1, 2], atol=1e-6)
    assert hits.face_ids[1] == -1


@pytest.mark.parametrize("one_origin", [False, True])
def test_rays_cast_in_blocks_get_the_answers_of_one_open3d_call(one_origin):
    """RayCaster.cast builds its float32 rays with OpenCV, block by block; the answers are those of one
    Open3D call on the rays numpy rounds, across block edges, for misses, NaN, zero and -0.0 directions."""
    offset = np.array([5e5, 8e6, 0.0])
    mesh = wavy(tuple(offset), n=40)
    rc = RayCaster(mesh)
    n = raycast._CAST_BLOCK + 1234
    rng = np.random.default_rng(3)
    o = offset + np.column_stack([rng.uniform(-2, 12, n), rng.uniform(-2, 12, n), rng.uniform(1, 3, n)])
    if one_origin:
        o = offset + np.array([5.0, 5.0, 2.0])
    d = np.column_stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), -np.ones(n)])
    d[:50, :2] = -0.0
    d[50:60] = np.nan
    d[60:70] = 0.0
    hits = rc.cast(o, d, normals=True)
    rays = np.hstack([np.broadcast_to(o, (n, 3)) - rc.origin, d]).astype(np.float32)
    ans = rc._scene.cast_rays(o3d.core.Tensor(rays))
    assert hits.hit.mean() > 0.3 and (~hits.hit).sum() >= 20
    np.testing.assert_array_equal(hits.face_ids, ans["primitive_ids"].numpy().view(np.int32).astype(np.int64))
    np.testing.assert_array_equal(hits._t, ans["t_hit"].numpy().astype(np.float64))
    np.testing.assert_array_equal(hits.normals, ans["primitive_normals"].numpy())
    assert hits.face_ids.dtype == np.int64 and hits.distances.dtype == np.float64
