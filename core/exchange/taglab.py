"""TagLab projects (github cnr-isti-vclab/TagLab): written field by field as its loader reads them, and
read back by `read_taglab_project`, a reader written from that format (the checks TagLab's loader makes).

Format (TagLab source/Project.py, Image.py, Blob.py, Label.py, Correspondences.py; docs/change.md):
- top level: only Project's keys (an unknown key makes TagLab's Project(**data) fail);
- `labels`: {class name: {id, name, fill [r,g,b], border, visible, description}};
- `images`: one map per survey: id, name, acquisition_date "YYYY-MM-DD", map_px_to_mm_factor (mm per
  pixel, a string), width, height, channels [{filename, type "RGB"}, {filename, type "DEM"}] (the ortho and
  DEM GeoTIFFs, core/exchange/export.py `taglab_geotiffs`), georef_filename "", annotations
  {"regions": [...], "points": []};
- region (TagLab's Blob: one connected region; a colony whose outline has several parts is several regions
  tied by data.reeflift_colony_id, "instance name" and note, `region_colony`): bbox [top, left, width, height]
  (contour extent padded 4 px), centroid [x, y], area and perimeter (px: the outline's, shown by TagLab as
  written), contour (N, 2) (x, y) with pixel centres at integers, inset so that TagLab's mask of it covers
  the outline's area (`taglab_rings`), "inner contours", "class name", "class color",
  "instance name", "blob name", id, note, deep_extreme_points (older TagLab reads it), data;
- `correspondences`: {"<src>-<tgt>": {source, target, correspondences: rows}}, row = [genet, blob1, blob2,
  area1 cm^2, area2 cm^2, class, action (born|dead|grow|shrink|same|n/s), split/fuse (none|split|fuse)],
  blob to blob: a colony of k parts matched to one of m parts is k x m rows (`correspondence_rows`).
"""
from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import cv2
import numpy as np
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.ops import nearest_points, unary_union

from core.errors import InputError

PROJECT_KEYS = {"filename", "labels", "images", "correspondences", "working_area", "dictionary_name",
                "dictionary_description", "genet", "region_attributes", "spatial_reference_system", "metadata",
                "image_metadata_template", "markers"}
IMAGE_KEYS = {"rect", "map_px_to_mm_factor", "width", "height", "annotations", "layers", "channels", "id", "name",
              "workspace", "export_dataset_area", "acquisition_date", "georef_filename", "metadata",
              "sampling_areas", "grid"}
REGION_REQUIRED = ("bbox", "centroid", "area", "perimeter", "contour", "inner contours", "class name",
                   "instance name", "blob name", "id", "note")
LABEL_KEYS = {"id", "name", "description", "fill", "border", "visible"}
ACTIONS = {"born", "dead", "grow", "shrink", "same", "n/s"}
SPLIT_FUSE = {"none", "split", "fuse", "n/s"}
BBOX_PAD = 4
GROW_THRESHOLD = 1.05  # TagLab re-derives grow/shrink/same from the areas with it
INSET_STEPS = (0.5, 0.6, 0.7, 0.8, 0.4, 0.3, 0.2, 0.1, 0.0)  # pixels, see taglab_rings
BRIDGE_PX = 0.1  # width of the hairlines joining the pieces an inset cuts a thin outline into
MIN_PART_PX = 1.0  # outline parts under a pixel of area are left out (a dot, or nothing, in TagLab's mask)


def _ring_length(ring: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.vstack([ring, ring[:1]]), axis=0), axis=1).sum())


def taglab_mask(contour: np.ndarray, holes: list[np.ndarray], bbox) -> np.ndarray:
    """The (bbox height, bbox width) uint8 mask TagLab's Blob.getMask draws of a region: the contour
    rounded to pixel centres, filled with cv2.fillPoly (so every pixel the rounded outline touches is in),
    each hole filled with 0 the same way; bbox [top, left, width, height]. TagLab's area of a region is
    this mask's sum wherever it recomputes it (Blob.updateUsingMask: any edit of the blob); its mask
    overlaps match regions between maps (Correspondences). Our writer and reader both use it."""
    top, left, w, h = (int(v) for v in bbox)
    mask = np.zeros((h, w), np.uint8)
    org = np.array([left, top])
    cv2.fillPoly(mask, [np.round(np.asarray(contour)).astype(np.int32) - org], 1)
    for hole in holes:
        cv2.fillPoly(mask, [np.round(np.asarray(hole)).astype(np.int32) - org], 0)
    return mask


def _bbox(outer: np.ndarray) -> list[int]:
    lo, hi = outer.min(axis=0), outer.max(axis=0)  # TagLab's Mask.pointsBox(contour, 4)
    return [int(lo[1] - BBOX_PAD), int(lo[0] - BBOX_PAD), int(hi[0] - lo[0] + 2 * BBOX_PAD),
            int(hi[1] - lo[1] + 2 * BBOX_PAD)]


def _shrunk_ring(ring: np.ndarray, d: float) -> np.ndarray | None:
    """The ring (N, 2) of the polygon it bounds shrunk by d pixels (mitred corners): an outer ring moves
    into the tissue, a hole's ring out into it (the hole shrinks). Where the polygon falls apart at d (a
    neck thinner than 2 d: a gorgonian's fan, a branch) its pieces are joined again by hairlines (BRIDGE_PX
    wide, inside the polygon) along the shortest links between them, as TagLab's mask draws a one-pixel
    neck: a line of pixels. None where it vanishes or cannot be joined inside the polygon."""
    if d == 0:
        return ring
    whole = Polygon(ring)
    out = whole.buffer(-d, join_style=2)
    pieces = sorted(getattr(out, "geoms", [out]), key=lambda g: -g.area)
    pieces = [g for g in pieces if not g.is_empty]
    if not pieces or pieces[0].area < 0.25:
        return None
    joined = pieces[0]
    for g in pieces[1:]:
        link = LineString(nearest_points(joined, g)).buffer(BRIDGE_PX / 2, join_style=2).intersection(whole)
        joined = unary_union([joined, link, g])
    if not isinstance(joined, Polygon):
        return None
    return np.asarray(joined.exterior.coords)[:-1]


def taglab_rings(outer: np.ndarray, holes: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """The contour and holes to write for an outline of pixel rings (pixel centres at integers), so that
    TagLab's mask (taglab_mask) covers the outline's area: TagLab fills every pixel its rounded contour
    touches, half a boundary pixel too many per pixel of boundary (+34 % on a 52 px colony at 10 mm/px),
    so the outer ring goes INSET_STEPS pixels in and each hole's ring as far out (the hole shrinks). Of
    the insets the one whose mask area is nearest the outline's is kept; an inset at which the outline
    falls apart (a part thinner than a pixel) is skipped, a hole that vanishes keeps its own ring, and
    inset 0 (the outline itself) is always a candidate. -> (contour (N, 2), holes, mask of it)."""
    target = Polygon(outer, holes).area
    best = None
    for d in INSET_STEPS:
        c = _shrunk_ring(outer, d)
        if c is None:
            continue
        hh = [h if (g := _shrunk_ring(h, d)) is None else g for h in holes]
        c, hh = np.round(c, 2), [np.round(h, 2) for h in hh]  # as written, so the mask is TagLab's
        mask = taglab_mask(c, hh, _bbox(c))
        err = abs(float(mask.sum()) - target)
        if mask.any() and (best is None or err < best[0]):
            best = (err, c, hh, mask)
    if best is None:  # not one pixel centre at any inset: the outline as it is
        c, hh = np.round(outer, 2), [np.round(h, 2) for h in holes]
        return c, hh, taglab_mask(c, hh, _bbox(c))
    return best[1], best[2], best[3]


def region_from_polygon(polygon: Polygon, grid, region_id: int, class_name: str, class_color, name: str,
                        note: str = "", data: dict | None = None) -> dict:
    """A TagLab region of one ground-plane polygon (outer ring and holes) on an OrthoGrid's pixels. TagLab
    shows `area` and `perimeter` as written (Blob.fromDict): the outline's area and perimeter in pixels,
    the numbers reeflift reports; the contour is inset (taglab_rings) so that the mask TagLab draws and
    recomputes areas from on an edit covers that area too."""
    outer = grid.to_pixels(np.asarray(polygon.exterior.coords)[:-1])
    holes = [grid.to_pixels(np.asarray(r.coords)[:-1]) for r in polygon.interiors]
    contour, inner, mask = taglab_rings(outer, holes)
    bbox = _bbox(contour)
    top, left = bbox[0], bbox[1]
    ys, xs = np.nonzero(mask)
    cx, cy = (xs.mean() + left, ys.mean() + top) if len(xs) else tuple(outer.mean(axis=0))
    return {
        "bbox": bbox, "centroid": [math.trunc(cx * 10) / 10, math.trunc(cy * 10) / 10],
        "area": round(float(Polygon(outer, holes).area), 2),
        "perimeter": round(_ring_length(outer) + sum(_ring_length(hh) for hh in holes), 2),
        "contour": contour.tolist(), "inner contours": [hh.tolist() for hh in inner],
        "deep_extreme_points": np.zeros((4, 2)).tolist(), "class name": class_name,
        "class color": [int(v) for v in class_color], "instance name": name,
        "blob name": f"c-{region_id:d}-{cx:.1f}x-{cy:.1f}y", "id": int(region_id), "note": note,
        "data": data or {},
    }


def colony_regions(outlines: dict[int, MultiPolygon], class_of: dict[int, tuple[str, tuple]], grid,
                   extra: dict[int, dict] | None = None) -> tuple[list[dict], list[str], int]:
    """Regions of colonies {id: outline}. TagLab's blob is one connected region (outer contour + holes), so
    each outline part becomes its own blob of the colony's class: the largest part keeps id = colony id, the
    others get ids above every colony id of the map; all carry the colony id in `data` (reeflift_colony_id),
    `instance name` ("colony <id>") and `note` (TagLab keeps all three on load), see `region_colony`. Parts
    under MIN_PART_PX pixels of area are left out. -> (regions, notes, number of parts left out)."""
    regions, notes, dropped = [], [], 0
    next_id = max(outlines, default=0) + 1
    px2 = grid.res * grid.res  # ground area of a pixel
    for cid in sorted(outlines):
        poly = outlines[cid]
        if poly.is_empty:
            notes.append(f"colony {cid}: no outline (no facet seen from above)")
            continue
        parts = sorted(poly.geoms, key=lambda p: -p.area)
        kept = [p for p in parts if p.area / px2 >= MIN_PART_PX]
        small = len(parts) - len(kept)
        dropped += small
        if small:
            notes.append(f"colony {cid}: {small} outline part(s) under {MIN_PART_PX:g} px left out "
                         f"({sum(p.area for p in parts[len(kept):]) / px2:.2f} pixels of area, "
                         f"{100 * (1 - sum(p.area for p in kept) / poly.area):.2f}% of its area)"
                         + ("" if kept else ": no region"))
        name, colour = class_of[cid]
        ids = [cid] + list(range(next_id, next_id + len(kept) - 1)) if kept else []
        next_id += max(len(kept) - 1, 0)
        for k, (rid, part) in enumerate(zip(ids, kept)):
            note = f"reeflift colony {cid}" + ("" if len(kept) == 1 else f": part {k + 1} of {len(kept)} "
                                                f"({100 * part.area / poly.area:.1f}% of its area)")
            data = {**((extra or {}).get(cid) or {}), "reeflift_colony_id": int(cid), "reeflift_part": k + 1,
                    "reeflift_parts": len(kept)}
            regions.append(region_from_polygon(part, grid, rid, name, colour, f"colony {cid}", note, data))
    return regions, notes, dropped


def region_colony(region: dict) -> int:
    """The reeflift colony a TagLab region is part of: its `data` reeflift_colony_id, else (TagLab versions
    that drop `data`) its "colony <id>" instance name, else its own id (a region drawn in TagLab)."""
    cid = (region.get("data") or {}).get("reeflift_colony_id")
    if cid is not None:
        return int(cid)
    name = str(region.get("instance name", ""))
    if name.startswith("colony ") and name[7:].isdigit():
        return int(name[7:])
    return int(region["id"])


def labels_block(vocabulary) -> dict:
    out = {"Empty": {"id": "Empty", "name": "Empty", "fill": [255, 255, 255], "border": [200, 200, 200],
                     "visible": True, "description": ""}}
    for cid in vocabulary.ids:
        n = vocabulary.name(cid)
        out[n] = {"id": n, "name": n, "fill": [int(v) for v in vocabulary.colour(cid)], "border": [200, 200, 200],
                  "visible": True, "description": f"reeflift class id {cid}"}
    return out


def image_block(map_id: str, name: str, date: str, png_name: str, width: int, height: int, mm_per_px: float,
                regions: list[dict], dem_name: str | None = None) -> dict:
    """A map: channel 0 the RGB image `png_name` (a PNG or GeoTIFF), then the DEM GeoTIFF `dem_name` when given
    (TagLab's 2.5D surface area reads band 1 of a channel of type "DEM")."""
    channels = [{"filename": png_name, "type": "RGB"}] + ([{"filename": dem_name, "type": "DEM"}] if dem_name else [])
    return {"rect": [0.0, 0.0, float(width), float(height)], "map_px_to_mm_factor": f"{mm_per_px:.6g}",
            "width": int(width), "height": int(height), "annotations": {"regions": regions, "points": []},
            "layers": [], "channels": channels, "id": map_id, "name": name,
            "acquisition_date": date, "georef_filename": "", "metadata": {}}


def _action(a1: float, a2: float) -> str:
    return "grow" if a2 > GROW_THRESHOLD * a1 else "shrink" if a2 < a1 / GROW_THRESHOLD else "same"


def correspondence_rows(transitions: list[dict], blobs_a: dict[int, list[tuple[int, float]]],
                        blobs_b: dict[int, list[tuple[int, float]]], class_name: dict[int, str]) -> list[list]:
    """TagLab rows [genet, blob1, blob2, area1, area2, class, action, split/fuse] of reeflift transitions
    between colonies; blobs_x: colony id -> [(blob id, area cm^2)] of its parts. TagLab's table is blob to
    blob, so a transition gives a row per pair of parts of its colonies (k x m for a colony of k parts
    matched to one of m; born/dead: one row per part), all with the transition's split/fuse (fission: split,
    fusion: fuse). Action: a 1:1 row of two single-part colonies gets grow/shrink/same (as TagLab derives
    it); a row between parts gets "n/s", TagLab's own action for a many-blob match, which its loader leaves
    as is (it would re-derive grow/shrink/same from the part's area, not the colony's); fission and fusion
    rows of whole colonies keep the transition's action on the summed areas."""
    rows = []
    for t in transitions:
        a, b, kind = t["a"], t["b"], t["type"]
        if kind == "born":
            rows += [[-1, -1, bid, 0.0, ar, class_name[j], "born", "none"] for j in b for bid, ar in blobs_b[j]]
        elif kind == "dead":
            rows += [[-1, bid, -1, ar, 0.0, class_name[i], "dead", "none"] for i in a for bid, ar in blobs_a[i]]
        else:
            flag = "fuse" if len(a) > 1 else "split" if len(b) > 1 else "none"
            whole = _action(sum(ar for i in a for _, ar in blobs_a[i]), sum(ar for j in b for _, ar in blobs_b[j]))
            parted = any(len(blobs_a[i]) > 1 for i in a) or any(len(blobs_b[j]) > 1 for j in b)
            for i in a:
                for j in b:
                    for b1, a1 in blobs_a[i]:
                        for b2, a2 in blobs_b[j]:
                            act = "n/s" if parted else _action(a1, a2) if flag == "none" else whole
                            rows.append([-1, b1, b2, a1, a2, class_name[i], act, flag])
    return rows


def project_dict(images: list[dict], labels: dict, correspondences: dict, name: str = "reeflift export") -> dict:
    return {"filename": f"{name}.json", "labels": labels, "images": images, "correspondences": correspondences,
            "dictionary_name": "reeflift", "dictionary_description": "classes of the reeflift vocabulary",
            "spatial_reference_system": None, "metadata": {"generator": "reeflift"}}


def write_project_zip(path: str | Path, project: dict, pngs: dict[str, bytes], extra_files: dict[str, bytes] | None = None,
                      project_name: str = "project.json") -> None:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr(project_name, json.dumps(project, indent=1))
        for n, b in pngs.items():
            z.writestr(n, b)
        for n, b in (extra_files or {}).items():
            z.writestr(n, b)


# -- the reader -----------------------------------------------------------------------------------------
def _contour(v, where: str, source: str) -> np.ndarray:
    if isinstance(v, str):  # TagLab's packed form: first point x10, then deltas x10
        nums = np.array([int(x) for x in v.split()], dtype=np.float64)
        return (np.cumsum(nums.reshape(-1, 2), axis=0) / 10.0) if len(nums) % 2 == 0 else _bad(source, where, "odd count")
    arr = np.asarray(v, dtype=np.float64)
    if arr.ndim == 1:
        return np.cumsum(arr.reshape(-1, 2), axis=0) / 10.0
    if arr.ndim != 2 or arr.shape[1] != 2:
        _bad(source, where, f"contour must be N x 2, got shape {arr.shape}")
    return arr


def _bad(source, where, problem):
    raise InputError(source, where, problem)


def read_taglab_project(path: str | Path) -> dict:
    """Read a TagLab project (.json, or a .zip holding one and its images) checking what TagLab's loader
    needs; returns {"project": dict, "maps": {id: {"regions": {id: {"contour" (N, 2), "holes", ...}},
    "colonies": {colony id: {"regions": [ids, largest first], "class", "area_px", "perimeter_px",
    "mask_area_px", "contour_perimeter_px"}} (the regions regrouped by `region_colony`; area_px and
    perimeter_px: as stored, what TagLab shows; mask_area_px: its taglab_mask's pixels, the area TagLab
    computes on an edit; contour_perimeter_px: the contours' polyline length, TagLab's calculatePerimeter), "width", "height", "mm_per_px", "date", "image": (H, W, 3) uint8
    or None}}, "correspondences": {key: rows}, "colony_correspondences": {key: rows of colonies (below)}}.
    Raises InputError naming the field on anything TagLab would reject or mis-read."""
    path = Path(path)
    files: dict[str, bytes] = {}
    if path.suffix == ".zip":
        with zipfile.ZipFile(path) as z:
            files = {n: z.read(n) for n in z.namelist()}
        js = [n for n in files if n.endswith(".json")]
        js = ["project.json"] if "project.json" in files else js
        if len(js) != 1:
            _bad(path, "zip", f"expected one project .json, found {len(js)}")
        data = json.loads(files[js[0]])
    else:
        data = json.loads(path.read_text())
    src = str(path)
    if "Map File" in data:
        _bad(src, "Map File", "legacy project (TagLab's loadOldProject): not supported here")
    unknown = set(data) - PROJECT_KEYS
    if unknown:
        _bad(src, "top level", f"unknown keys {sorted(unknown)} (TagLab's Project(**data) raises TypeError)")
    labels = data.get("labels", {})
    for k, lab in labels.items():
        if set(lab) - LABEL_KEYS or not {"id", "name"} <= set(lab):
            _bad(src, f"labels.{k}", f"keys {sorted(lab)}: id and name required, only {sorted(LABEL_KEYS)} allowed")
    maps = {}
    for n, img in enumerate(data.get("images", [])):
        where = f"images[{n}]"
        if set(img) - IMAGE_KEYS:
            _bad(src, where, f"unknown keys {sorted(set(img) - IMAGE_KEYS)} (TagLab's Image(**img) raises)")
        for k in ("id", "width", "height", "channels", "acquisition_date", "map_px_to_mm_factor"):
            if k not in img:
                _bad(src, f"{where}.{k}", "missing")
        try:
            import datetime

            datetime.date.fromisoformat(img["acquisition_date"])
        except (TypeError, ValueError):
            _bad(src, f"{where}.acquisition_date", f"{img['acquisition_date']!r} is not YYYY-MM-DD "
                 "(TagLab silently replaces it with 1955-11-05)")
        try:
            mm = float(img["map_px_to_mm_factor"]) if img["map_px_to_mm_factor"] != "" else 1.0
        except ValueError:
            _bad(src, f"{where}.map_px_to_mm_factor", "not a number")
        if img.get("georef_filename", "") not in ("", None) and img["georef_filename"] not in files:
            _bad(src, f"{where}.georef_filename", "names a file that is not there (TagLab opens it on load)")
        if not img["channels"]:
            _bad(src, f"{where}.channels", "empty: TagLab displays channel 0")
        picture = None
        if files:
            for k, ch in enumerate(img["channels"]):  # TagLab opens every channel (a missing one: a file dialog)
                if ch.get("filename") not in files:
                    _bad(src, f"{where}.channels[{k}].filename", f"{ch.get('filename')} not in the zip")
                if ch.get("type") not in ("RGB", "DEM"):
                    _bad(src, f"{where}.channels[{k}].type", f"{ch.get('type')!r}: TagLab knows RGB and DEM")
            fn = img["channels"][0]["filename"]
            picture = cv2.imdecode(np.frombuffer(files[fn], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
            if picture.shape[1] != img["width"] or picture.shape[0] != img["height"]:
                _bad(src, f"{where}.width/height", f"{img['width']}x{img['height']} but the image is "
                     f"{picture.shape[1]}x{picture.shape[0]}")
        ann = img.get("annotations", {"regions": []})
        regions_in = ann if isinstance(ann, list) else ann.get("regions", [])
        regions = {}
        for r_i, reg in enumerate(regions_in):
            rw = f"{where}.annotations.regions[{r_i}]"
            for k in REGION_REQUIRED:
                if k not in reg:
                    _bad(src, f"{rw}.{k}", "missing (TagLab's Blob.fromDict needs it)")
            if int(reg["id"]) in regions:
                _bad(src, f"{rw}.id", f"duplicate id {reg['id']} (TagLab silently renumbers it)")
            if reg["class name"] not in labels and reg["class name"] != "Empty":
                _bad(src, f"{rw}.class name", f"{reg['class name']!r} not in labels (drawn as an unknown red class)")
            bbox = reg["bbox"]
            if len(bbox) != 4 or any(int(v) != v for v in bbox):
                _bad(src, f"{rw}.bbox", "must be 4 integers [top, left, width, height]")
            contour = _contour(reg["contour"], f"{rw}.contour", src)
            holes = [_contour(h, f"{rw}.inner contours", src) for h in reg["inner contours"]]
            regions[int(reg["id"])] = {
                "contour": contour, "holes": holes, "class": reg["class name"],
                # TagLab shows area and perimeter as stored (Blob.fromDict); its mask (getMask), which any
                # edit recomputes the area from, and its polyline length of the contours (calculatePerimeter)
                "area_px": float(reg["area"]), "perimeter_px": float(reg["perimeter"]),
                "mask_area_px": float(taglab_mask(contour, holes, bbox).sum()),
                "contour_perimeter_px": _ring_length(contour) + sum(_ring_length(h) for h in holes),
                "bbox": [int(v) for v in bbox], "centroid": [float(v) for v in reg["centroid"]],
                "data": reg.get("data", {}), "note": reg["note"], "colony": region_colony(reg)}
        if img["id"] in maps:
            _bad(src, f"{where}.id", f"duplicate map id {img['id']!r}")
        maps[img["id"]] = {"regions": regions, "colonies": _colonies(regions, src, where),
                           "width": int(img["width"]), "height": int(img["height"]),
                           "mm_per_px": mm, "date": img["acquisition_date"], "image": picture, "name": img.get("name")}
    corr = {}
    for key, table in data.get("correspondences", {}).items():
        s, t = table.get("source"), table.get("target")
        if key != f"{s}-{t}":
            _bad(src, f"correspondences.{key}", f"key must be '<source>-<target>' ({s}-{t})")
        if s not in maps or t not in maps:
            _bad(src, f"correspondences.{key}", "source or target is not a map id")
        rows = []
        for r_i, row in enumerate(table.get("correspondences", [])):
            row = [-1] + list(row) if len(row) == 7 else list(row)
            if len(row) != 8:
                _bad(src, f"correspondences.{key}[{r_i}]", f"{len(row)} columns (7 or 8)")
            b1, b2 = int(row[1]), int(row[2])
            if b1 == -1 and b2 == -1:
                continue  # TagLab drops these
            for b, m in ((b1, s), (b2, t)):
                if b != -1 and b not in maps[m]["regions"]:
                    _bad(src, f"correspondences.{key}[{r_i}]", f"blob {b} not a region of map {m} (crashes TagLab's genets)")
            if row[6] not in ACTIONS or row[7] not in SPLIT_FUSE:
                _bad(src, f"correspondences.{key}[{r_i}]", f"action {row[6]!r} / split-fuse {row[7]!r} unknown")
            rows.append(row)
        corr[key] = rows
    colony_corr = {key: colony_rows(rows, maps[data["correspondences"][key]["source"]],
                                    maps[data["correspondences"][key]["target"]]) for key, rows in corr.items()}
    return {"project": data, "maps": maps, "correspondences": corr, "colony_correspondences": colony_corr}


def _colonies(regions: dict[int, dict], source: str, where: str) -> dict[int, dict]:
    out: dict[int, dict] = {}
    for rid, r in sorted(regions.items(), key=lambda kv: -kv[1]["area_px"]):
        c = out.setdefault(r["colony"], {"regions": [], "class": r["class"], "area_px": 0.0, "perimeter_px": 0.0,
                                         "mask_area_px": 0.0, "contour_perimeter_px": 0.0})
        if c["class"] != r["class"]:
            _bad(source, f"{where}.annotations.regions (id {rid})", f"part of colony {r['colony']} with class "
                 f"{r['class']!r}, another part has {c['class']!r}")
        c["regions"].append(rid)
        for k in ("area_px", "perimeter_px", "mask_area_px", "contour_perimeter_px"):
            c[k] += r[k]
    return out


def colony_rows(rows: list[list], source: dict, target: dict) -> list[list]:
    """TagLab's blob-to-blob rows regrouped by colony (-1 stays -1): one row [colony1, colony2, area1 cm^2,
    area2 cm^2, class, action, split/fuse] per colony pair, areas summed over the colonies' parts, a 1:1
    pair's action re-derived from those sums with TagLab's 1.05 rule (its rule for a whole blob)."""
    out: dict[tuple[int, int], list] = {}
    for _, b1, b2, _, _, cls, act, flag in rows:
        c1 = source["regions"][b1]["colony"] if b1 != -1 else -1
        c2 = target["regions"][b2]["colony"] if b2 != -1 else -1
        if (c1, c2) in out:
            continue
        a1 = area_cm2(source["colonies"][c1]["area_px"], source["mm_per_px"]) if c1 != -1 else 0.0
        a2 = area_cm2(target["colonies"][c2]["area_px"], target["mm_per_px"]) if c2 != -1 else 0.0
        if c1 != -1 and c2 != -1 and flag == "none" and act in ("grow", "shrink", "same", "n/s"):
            act = _action(a1, a2)
        out[(c1, c2)] = [c1, c2, a1, a2, cls, act, flag]
    return list(out.values())


def area_cm2(area_px: float, mm_per_px: float) -> float:
    """TagLab's area in cm^2 of a region of area_px pixels."""
    return area_px * mm_per_px * mm_per_px / 100.0


def png_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
