"""Registration of two surveys by the markers both camera files carry (core/change/registration.py),
on hand-built surveys written as real files (mesh.ply, Metashape cameras.xml with markers)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.cameras import Camera, CameraSet, FileReference, Intrinsics, look_at
from core.change.registration import apply, register_by_markers, register_surveys, transform_error
from core.errors import InputError
from core.io.mesh import save_mesh
from core.io.metashape import write_metashape_xml
from core.markers import Marker, MarkerProjection
from core.mesh import Mesh
from core.survey import load_survey
from core.synth.terrain import grid_faces

INTR = Intrinsics(1600, 1200, 1300.0, 1300.0, 799.5, 599.5)
# coded targets on the substrate of a 6 x 4 m plot (x, y); z from the terrain
TARGET_XY = np.array([[0.6, 0.5], [5.3, 0.7], [5.1, 3.4], [0.8, 3.2], [3.0, 2.1], [2.2, 1.0]])


def _height(x, y):
    return 0.15 * np.sin(1.3 * x) * np.cos(1.7 * y) + 0.05 * np.sin(4.1 * x + 1)


def _world():
    n = 100
    x, y = np.meshgrid(np.linspace(0, 6, n), np.linspace(0, 4, n))
    mesh = Mesh(np.stack([x.ravel(), y.ravel(), _height(x, y).ravel()], 1), grid_faces(n, n),
                face_labels=np.zeros(2 * (n - 1) ** 2, np.int64))
    cams = [Camera(f"IMG_{i}_{j}", INTR, look_at(np.array([x0, y0, 4.0]), np.array([x0, y0, 0.0]),
                                                  up=np.array([0.0, 1.0, 0.0])))
            for i, x0 in enumerate((1.0, 3.0, 5.0)) for j, y0 in enumerate((1.0, 3.0))]
    targets = np.column_stack([TARGET_XY, _height(TARGET_XY[:, 0], TARGET_XY[:, 1])])
    return mesh, cams, targets


def _similarity(deg=2.0, scale=1.01, shift=(0.06, -0.08, 0.04)):
    m = np.eye(4)
    axis = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
    m[:3, :3] = scale * Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()
    centre = np.array([3.0, 2.0, 0.0])
    m[:3, 3] = centre - m[:3, :3] @ centre + np.array(shift)
    return m


def _write_survey(root, m, labels, moved=None):
    """The world seen through the frame m (4, 4): mesh, cameras and markers `labels` (one per target,
    None: no marker there) projected into every camera that sees them. moved: {target index: offset (3,)}
    of a marker that stood elsewhere in this survey (knocked over, or another target under its label)."""
    mesh, cams, targets = _world()
    rot = m[:3, :3] / np.cbrt(np.linalg.det(m[:3, :3]))
    markers = {}
    for j, label in enumerate(labels):
        if label is None:
            continue
        p = targets[j] + (moved or {}).get(j, 0.0)
        proj = []
        for c in cams:  # a similarity changes no pixel: the world camera's pixel is the survey's
            uv = c.project(p[None])[0]
            if np.all(np.isfinite(uv)) and 0 <= uv[0] < INTR.width and 0 <= uv[1] < INTR.height:
                proj.append(MarkerProjection(c.label, float(uv[0]), float(uv[1])))
        markers[j] = Marker(j, label, projections=proj)
    cs = CameraSet([c.with_pose(np.block([[rot @ c.pose[:3, :3], apply(m, c.pose[:3, 3][None]).T],
                                          [np.zeros((1, 3)), np.ones((1, 1))]])) for c in cams],
                   reference=FileReference(markers=markers))
    root.mkdir(parents=True)
    save_mesh(root / "mesh.ply", Mesh(apply(m, mesh.vertices), mesh.faces, face_labels=mesh.face_labels))
    write_metashape_xml(root / "cameras.xml", cs, version="1.7.0")
    return load_survey(root)


LABELS = [f"target {j + 1}" for j in range(len(TARGET_XY))]


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("markers")
    m = _similarity()
    return _write_survey(root / "a", np.eye(4), LABELS), _write_survey(root / "b", m, LABELS), m


def test_shared_markers_give_the_similarity_exactly(pair):
    a, b, m = pair
    assert all(mk.position is not None and mk.used >= 2 for mk in b.cameras.markers.values())
    fit, summary = register_by_markers(b.cameras.markers, a.cameras.markers)
    assert fit is not None and fit.used.all() and "6 of 6" in summary
    np.testing.assert_allclose(fit.transform, np.linalg.inv(m), atol=1e-9)
    assert fit.rms < 1e-9
    reg = register_surveys(b, a, "markers", refine=False)
    assert reg.method == "markers" and reg.residual_rms < 1e-4  # the meshes meet where the markers say
    doc = reg.to_json()
    assert doc["method"] == "markers" and doc["markers"]["n_used"] == 6 and doc["markers"]["rms"] < 1e-9
    assert [r["label"] for r in doc["markers"]["per_marker"]] == sorted(LABELS)


def test_auto_uses_the_markers_and_refines_by_icp(pair):
    a, b, m = pair
    reg = register_surveys(b, a)  # auto, refined
    assert reg.method == "markers+icp" and reg.markers is not None
    assert transform_error(reg.transform, np.linalg.inv(m), b.mesh.vertices)["rms"] < 0.003
    assert reg.to_json()["markers"]["rms_final"] < 0.003


def test_too_few_shared_markers_fall_back_to_icp_with_a_note(tmp_path, pair):
    a, _, m = pair
    # two labels shared; the others renamed in the second survey (other targets), one not placed
    labels = LABELS[:2] + ["other 3", "other 4", None, "other 6"]
    b = _write_survey(tmp_path / "b2", m, labels)
    fit, why = register_by_markers(b.cameras.markers, a.cameras.markers)
    assert fit is None and "2 marker label(s)" in why
    reg = register_surveys(b, a, "auto")
    assert reg.method == "icp" and reg.markers is None and "2 marker label(s)" in reg.note
    assert transform_error(reg.transform, np.linalg.inv(m), b.mesh.vertices)["rms"] < 0.005
    with pytest.raises(InputError, match="markers"):
        register_surveys(b, a, "markers")
    assert register_surveys(b, a, "icp").method == "icp"  # asked for: no markers tried


def test_a_marker_that_stands_elsewhere_is_flagged_by_its_residual(tmp_path, pair):
    a, _, m = pair
    b = _write_survey(tmp_path / "b3", m, LABELS, moved={4: np.array([0.05, -0.03, 0.0])})
    fit, summary = register_by_markers(b.cameras.markers, a.cameras.markers)
    k = fit.labels.index("target 5")
    assert not fit.used[k] and fit.used.sum() == 5 and "target 5" in summary
    # its residual says how far it stood from where the others put it (the offset, in a's frame)
    assert fit.residuals[k] == pytest.approx(np.hypot(0.05, 0.03), rel=1e-6)
    np.testing.assert_allclose(fit.transform, np.linalg.inv(m), atol=1e-9)  # the others still give it exactly
    assert fit.rms < 1e-9 and fit.to_json()["dropped"] == ["target 5"]


def test_compare_colonies_reports_the_method(pair):
    from core.change.compare import compare_colonies
    from core.lifting.colony import Colony

    a, b, m = pair
    faces = np.flatnonzero(np.linalg.norm(a.mesh.face_centroids[:, :2] - [3.0, 2.0], axis=1) < 0.3)

    def colony(survey):
        return Colony(id=1, class_id=3, class_name="x", score=1.0, box=np.zeros(6), face_ids=faces,
                      detection_indices=np.zeros(0, np.int64), image_ids=np.zeros(0, np.int64))

    res = compare_colonies(a, [colony(a)], b, [colony(b)], method="area", registration_method="markers",
                           refine=False)
    assert res["registration"].method == "markers"
    assert [t["type"] for t in res["transitions"]] == ["same"]
