"""Small, hand-written survey files for the API tests."""
from __future__ import annotations

import io
import json

import numpy as np

# Two triangles over a unit square; face property `label` (1 = Acropora palmata, 0 = substrate).
PLY_LABELLED = b"""ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
element face 2
property list uchar int vertex_indices
property int label
end_header
0 0 0
1 0 0
1 1 0
0 1 0
3 0 1 2 1
3 0 2 3 0
"""

PLY_UNLABELLED = b"""ply
format ascii 1.0
element vertex 3
property float x
property float y
property float z
element face 1
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
1 1 0
3 0 1 2
"""

PLY_BROKEN = b"""ply
format ascii 1.0
element vertex 4
property float x
end_header
0 0
"""

LABELS_OK = b"1\n0\n"
LABELS_TOO_SHORT = b"1\n"  # the mesh has 2 faces


def metashape_xml(labels=("img_000", "img_001"), unaligned=()) -> bytes:
    cams = []
    for i, lab in enumerate(labels):
        t = f"1 0 0 {i * 0.5} 0 -1 0 0 0 0 -1 5 0 0 0 1"
        cams.append(f'<camera id="{i}" sensor_id="0" label="{lab}"><transform>{t}</transform></camera>')
    for j, lab in enumerate(unaligned):
        cams.append(f'<camera id="{100 + j}" sensor_id="0" label="{lab}"/>')
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<document version="1.4.0">
  <chunk label="Chunk 1" enabled="true">
    <sensors next_id="1">
      <sensor id="0" label="cam" type="frame">
        <resolution width="640" height="480"/>
        <property name="fixed" value="false"/>
        <calibration type="frame" class="adjusted">
          <resolution width="640" height="480"/>
          <f>500</f><cx>0</cx><cy>0</cy>
        </calibration>
      </sensor>
    </sensors>
    <cameras>{''.join(cams)}</cameras>
  </chunk>
</document>
""".encode()


def jpeg(width: int = 64, height: int = 48, quality: int = 90) -> bytes:
    """A real (decodable) JPEG of a smooth gradient."""
    from PIL import Image

    x = np.linspace(0, 255, width, dtype=np.uint8)[None, :].repeat(height, 0)
    rgb = np.stack([x, x[::-1], np.full_like(x, 128)], axis=-1)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


JPEG = jpeg()

CATEGORIES = [{"id": 1, "name": "Acropora palmata"}, {"id": 2, "name": "Orbicella"}]


def coco_annotations(names=("img_000.jpg", "img_001.jpg")) -> bytes:
    images = [{"id": i + 1, "file_name": n, "width": 640, "height": 480} for i, n in enumerate(names)]
    anns = [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 50, 40], "colony_id": 0}]
    return json.dumps({"images": images, "categories": CATEGORIES, "annotations": anns}).encode()


def coco_results() -> bytes:
    return json.dumps([{"image_id": 1, "category_id": 1, "bbox": [12, 11, 48, 40], "score": 0.9},
                       {"image_id": 2, "category_id": 2, "bbox": [100, 100, 30, 30], "score": 0.4}]).encode()


def npy(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr))
    return buf.getvalue()


def truth_colonies() -> bytes:
    return json.dumps([{"id": 0, "class_id": 1, "class_name": "Acropora palmata", "n_faces": 1,
                        "aabb": [0, 0, 0, 1, 1, 0.1], "surface_area": 0.5, "planar_area": 0.5}]).encode()


TEST_MAX_UPLOAD = 256 * 1024  # small limit for the 413 test


def H(token: str) -> dict:
    """Authorization header for an API key."""
    return {"Authorization": f"Bearer {token}"}
