"""A multi-frame Metashape chunk uploaded as a .psz through real HTTP: refused naming its frame count, read at the
`frame` form field; `frame` with a file that is no project refused by name."""
from __future__ import annotations

import numpy as np
from data import H

from tests.test_io_metashape_real_layout import _psz, _tree
from tests.test_markers import TARGETS, _cameras, _document

API = "/api/v1"


def test_frames_of_an_uploaded_project(client, keys, new_survey, tmp_path):
    aw = H(keys["a_write"])
    _, sid = new_survey()
    export = _document(tmp_path, _cameras(), bars=[("marker_ids", "0 1", 0.5 * float(np.linalg.norm(TARGETS[0] - TARGETS[1])))],
                       name="export.xml")
    psz = _psz(tmp_path, _tree(tmp_path, export, n_frames=3)).read_bytes()
    r = client.put(f"{API}/surveys/{sid}/cameras", files={"file": ("reef.psz", psz)}, headers=aw)
    assert r.status_code == 422 and "3 frames" in r.text, r.text
    r = client.put(f"{API}/surveys/{sid}/cameras", files={"file": ("reef.psz", psz)}, data={"frame": "1"}, headers=aw)
    assert r.status_code == 200, r.text
    meta = r.json()["files"][0]["meta"]
    assert meta["frame"] == 1 and meta["photos"]["IMG_0"] == "IMG_0_f1.JPG"
    r = client.put(f"{API}/surveys/{sid}/mesh", files={"file": ("reef.psz", psz)}, data={"frame": "2"}, headers=aw)
    assert r.status_code == 200 and r.json()["files"][0]["meta"]["n_faces"] == 3, r.text
    r = client.put(f"{API}/surveys/{sid}/cameras", files={"file": ("reef.psz", psz)}, data={"frame": "x"}, headers=aw)
    assert r.status_code == 422 and "frame" in r.text
    r = client.put(f"{API}/surveys/{sid}/cameras", files={"file": ("cameras.xml", export.read_bytes())},
                   data={"frame": "0"}, headers=aw)
    assert r.status_code == 422 and "frame" in r.text, r.text


def test_the_client_sends_frame_zero():
    from services.client import _project_fields

    assert _project_fields("Chunk 1", 0) == {"chunk": "Chunk 1", "frame": "0"}  # frame 0 is a choice, not "none"
    assert _project_fields(None, None) is None
