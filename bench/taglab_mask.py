"""Outline area vs the area of TagLab's mask (core.exchange.taglab.taglab_mask) of the written contours, and the
contours' polyline length vs the outline perimeter, on `tiny` seed S at 2, 5 and 10 mm/px.
Usage: .venv/bin/python bench/taglab_mask.py SEED"""
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from core.synth import generate_survey
from core.survey import load_survey
from core.exchange import taglab as tl
from core.exchange.export import taglab_frame
from core.lifting.outline import colony_outline
from core.evaluation.truth3d import truth_colonies

seed = int(sys.argv[1]) if len(sys.argv) > 1 else 0
root = Path(tempfile.mkdtemp())
generate_survey("tiny", seed, root / "a", progress=False)
s = load_survey(root / "a")
cols = truth_colonies(s.truth)
for c, rec in zip(cols, s.truth.colonies):
    c.id = int(rec["id"])
for mm in (2, 5, 10):
    res = mm / 1000.0
    _, up, meshes, grid = taglab_frame([s], None, res)
    outlines = {c.id: colony_outline(meshes[0], c.face_ids, up) for c in cols}
    regions, _, _ = tl.colony_regions(outlines, {c.id: ("x", (1, 2, 3)) for c in cols}, grid)
    rows = []
    for r in regions:
        c = np.array(r["contour"]); hh = [np.array(h) for h in r["inner contours"]]
        m = tl.taglab_mask(c, hh, r["bbox"]).sum()
        cp = tl._ring_length(c) + sum(tl._ring_length(h) for h in hh)
        rows.append((r["area"], m, r["perimeter"], cp))
    a = np.array(rows)
    err = (a[:, 1] - a[:, 0]) / a[:, 0]
    for lo, hi in ((1, 10), (10, 50), (50, 200), (200, 1e12)):
        sel = (a[:, 0] >= lo) & (a[:, 0] < hi)
        if sel.any():
            print(f"seed {seed} {mm} mm/px  area {lo:g}-{hi:g} px: n={sel.sum():3d} mask/outline-1 "
                  f"median {100*np.median(err[sel]):+.1f}% max|.| {100*np.abs(err[sel]).max():.1f}%  "
                  f"contour perimeter/outline-1 median {100*np.median(a[sel,3]/a[sel,2]-1):+.1f}%")
