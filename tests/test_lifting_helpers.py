"""Hand-built scenes for the lifting/evaluation tests: a heightfield with hemispherical-ish blobs,
known labels and colonies, nadir pinhole cameras, and oracle detections (projected true facets)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.boxes import Detections2D
from core.cameras import Camera, CameraSet, Intrinsics, look_at
from core.io.coco import CocoDataset
from core.mesh import Mesh
from core.survey import ImageInfo, Survey, Truth
from core.vocabulary import Vocabulary


def grid_mesh(n: int = 60, size: float = 4.0, blobs=(), z0: float = 0.0) -> Mesh:
    """n x n cell heightfield over [0, size]^2; blobs: (cx, cy, radius, height, class_id).
    face_properties["colony"] is the true colony index (-1 substrate)."""
    xs = np.linspace(0, size, n + 1)
    gx, gy = np.meshgrid(xs, xs)
    gz = np.full_like(gx, z0)
    for cx, cy, r, h, _ in blobs:
        d2 = ((gx - cx) ** 2 + (gy - cy) ** 2) / r ** 2
        gz = np.maximum(gz, z0 + h * np.sqrt(np.clip(1 - d2, 0, None)))
    v = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    cent = v[faces].mean(axis=1)
    labels = np.zeros(len(faces), dtype=np.int64)
    colony = np.full(len(faces), -1, dtype=np.int64)
    best = np.full(len(faces), np.inf)
    for k, (cx, cy, r, h, cls) in enumerate(blobs):
        d2 = ((cent[:, 0] - cx) ** 2 + (cent[:, 1] - cy) ** 2) / r ** 2
        m = (d2 < 1.0) & (d2 < best)
        labels[m], colony[m], best[m] = cls, k, d2[m]
    return Mesh(v, faces, labels, {"colony": colony})


def nadir_cameras(positions, height: float = 3.0, w: int = 640, h: int = 480, f: float = 400.0) -> CameraSet:
    intr = Intrinsics(w, h, f, f, w / 2, h / 2)
    cams = []
    for k, (x, y) in enumerate(positions):
        pose = look_at([x, y, height], [x, y, 0.0], up=[0.0, 1.0, 0.0])
        cams.append(Camera(f"img{k:03d}", intr, pose))
    return CameraSet(cams)


def oracle_boxes(mesh: Mesh, cam: Camera, min_visible: float = 0.5):
    """[(colony, class, xyxy)] of each colony's visible facets projected into the camera."""
    from core.raycast import RayCaster

    col = mesh.face_properties["colony"]
    ids = RayCaster(mesh).render_face_ids(cam, step=2)
    out = []
    for k in np.unique(col[col >= 0]):
        faces = np.flatnonzero(col == k)
        seen = np.isin(ids, faces)
        if seen.sum() < 4:
            continue
        ys, xs = np.nonzero(seen)
        box = np.array([xs.min() * 2, ys.min() * 2, xs.max() * 2 + 2, ys.max() * 2 + 2], dtype=np.float64)
        box[[0, 2]] = box[[0, 2]].clip(0, cam.width)
        box[[1, 3]] = box[[1, 3]].clip(0, cam.height)
        out.append((int(k), int(mesh.face_labels[faces[0]]), box))
    return out


def make_survey(blobs, positions, n: int = 60, size: float = 4.0, test_every: int = 1):
    """Survey with truth, annotations (oracle boxes) and oracle detections (score 0.9)."""
    mesh = grid_mesh(n, size, blobs)
    cams = nadir_cameras(positions)
    images, anns, dets = {}, [], []
    for k, cam in enumerate(cams.values()):
        iid = k + 1
        images[iid] = ImageInfo(iid, f"{cam.label}.jpg", None, cam.label, cam.width, cam.height)
        for col, cls, box in oracle_boxes(mesh, cam):
            anns.append({"id": len(anns) + 1, "image_id": iid, "category_id": cls, "colony_id": col,
                         "bbox": [box[0], box[1], box[2] - box[0], box[3] - box[1]], "area": 1.0, "iscrowd": 0})
            dets.append((iid, cls, box, 0.9))
    vocab = Vocabulary.default()
    coco = CocoDataset(images=[{"id": i, "file_name": im.file_name, "width": im.width, "height": im.height}
                               for i, im in images.items()],
                       categories=vocab.coco_categories(), annotations=anns)
    col = mesh.face_properties["colony"]
    truth_cols = []
    for k, (cx, cy, r, h, cls) in enumerate(blobs):
        f = np.flatnonzero(col == k)
        v = mesh.vertices[np.unique(mesh.faces[f])]
        truth_cols.append({"id": k, "class_id": cls, "class_name": vocab.name(cls), "n_faces": int(len(f)),
                           "aabb": list(np.concatenate([v.min(0), v.max(0)]))})
    names = [im.file_name for im in images.values()]
    survey = Survey(root=Path("."), mesh=mesh, cameras=cams, vocabulary=vocab, images=images, annotations=coco,
                    split={"train": [], "test": names[::test_every]},
                    truth=Truth(mesh.face_labels.copy(), col.copy(), truth_cols))
    d = Detections2D([x[0] for x in dets], [x[1] for x in dets], np.array([x[2] for x in dets]).reshape(-1, 4),
                     [x[3] for x in dets])
    return survey, d


TWO_BLOBS = ((1.5, 2.0, 0.5, 0.4, 1), (2.5, 2.0, 0.5, 0.4, 1), (1.0, 0.8, 0.3, 0.2, 2), (3.0, 3.2, 0.35, 0.3, 3))
POSITIONS = [(x, y) for x in (1.0, 2.0, 3.0) for y in (1.0, 2.0, 3.0)]


def test_same_class_overlaps_pairs_only_one_class_and_enough_overlap():
    import numpy as np

    from core.lifting.merge import same_class_overlaps

    boxes = np.array([[0, 0, 0, 2, 2, 1], [0.5, 0.5, 0, 1.5, 1.5, 1],  # 1 inside 0, same class: a pair
                      [0.2, 0.2, 0, 1, 1, 1],                          # inside 0 too, another class: none
                      [1.8, 0, 0, 3.8, 2, 1],                          # touches 0 by 10 %: below 0.5
                      [10, 10, 0, 11, 11, 1]], dtype=np.float64)
    i, j, r = same_class_overlaps(boxes, np.array([2, 2, 3, 2, 2]), 0.5)
    assert i.tolist() == [0] and j.tolist() == [1] and r.tolist() == [1.0]
    assert len(same_class_overlaps(np.zeros((0, 6)), np.zeros(0, int))[0]) == 0
