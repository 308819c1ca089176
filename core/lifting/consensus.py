"""The project's own lifting method: multi-view facet consensus ("consensus").

Per detection (all detections of all images cast together):
1. claims: a 16x16 grid of rays inset 5% into the box; hits on facets labelled with the detected class
   that fall inside the box's inscribed ellipse (scaled by `ellipse_scale`) seed the claim. The claim
   grows to every facet of the seeds' same-label connected components whose centroid projects into
   that ellipse in this view (region-growing within an elliptical frustum). The ellipse, not the box,
   because a coral's footprint fills the ellipse while the box corners are where neighbours intrude.
   A box side on the image border (within `border_px`) did not end where the colony does: there the
   region runs on out of frame for `border_reach` x the box's longer side (`in_claim_region`), so a view
   that sees only a colony's edge claims the colony's same-label facets beyond it, not a sliver.
2. association: detections of the same class in different views are linked when they share facets:
   shared / min(|claim_i in frame of view j|, |claim_j in frame of view i|) >= `min_share` (counting
   only what the other view could see, so a colony cut by the image border still links; the in-frame
   part is estimated from 16 sampled facets of each claim); the sharing counts are one sparse product
   D @ D.T. Links are applied strongest first, and never join two clusters that both hold a detection
   of the same image (two boxes in one view are two colonies): touching same-class neighbours share a
   label component and overlap in other views, so plain union-find (`one_per_view=False`) chains them.
   Exception: two boxes of one image whose claims overlap by Jaccard >= `same_view_iou` (one colony boxed
   twice) are joined first and count as one detection of their image.
3. colony facets: a cluster keeps the facets claimed by at least `facet_vote` x its best-voted facet;
   a cluster of one image's boxes that step 4 will drop (seen by too many views for one detection) takes
   no part in what follows (`lone_yield`: its facets all have relative vote 1 and would win the contest);
   a facet claimed by several clusters goes to the one where it has the highest relative vote (ties: the
   most votes); each
   cluster is split into edge-connected components (a chain of links cannot join two separate colonies),
   and components most of whose claiming detections claim both are regrouped (colonies of several parts),
   except two components that at least `apart_views` images boxed separately (core/lifting/apart.py);
   each colony's low flat facets are peeled from its outline (`trim_rings`, core/lifting/relief.py: the
   substrate a segmenter's labels bled onto).
4. view consensus: every image in scope that sees at least half of a colony's sampled facets (in frame,
   unoccluded by the mesh) is a view that could have detected it; a colony detected in fewer than
   `min_view_ratio` of those views is dropped (a detector's one-off false positive), unless
   `keep_single_view` and it was detected in one view only and nothing contradicts it (no detection of
   another view claims a quarter of its facets without supporting it).
Score = mean score of the supporting detections x detected/seen view ratio.
"""
from __future__ import annotations

import weakref
import zlib
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from core.boxes import Detections2D
from core.cameras import Camera
from core.cameras.view_cone import intrinsics_half_angle, may_image_spheres, view_cone
from core.errors import Cancelled
from core.lifting.apart import parts_kept_apart
from core.lifting.canonical import content_order
from core.lifting.consensus_params import ConsensusParams, consensus_params_from_dict  # noqa: F401 (re-exported)
from core.lifting.lift import cast_box_samples, grid_offsets
from core.lifting.refine import faces_aabb
from core.lifting.relief import trim_to_relief
from core.mesh import Mesh
from core.raycast import RayCaster
from core.lifting.refine import faces_in_box


@dataclass
class ConsensusColony:
    """class_id, face_ids (K,), detection_indices (D,), image_ids (D,), score, seen views."""

    class_id: int
    face_ids: np.ndarray
    box: np.ndarray
    detection_indices: np.ndarray
    image_ids: np.ndarray
    score: float
    n_seen: int
    n_detected: int


_COMPONENTS: "weakref.WeakKeyDictionary[Mesh, tuple]" = weakref.WeakKeyDictionary()


def label_components(mesh: Mesh) -> np.ndarray:
    """(F,) int64 id of each facet's same-label edge-connected component (-1 for substrate/unlabelled);
    cached per mesh while its labels stay the same (crc32 of the labels)."""
    lab = mesh.face_labels
    key = (mesh.n_faces, None if lab is None else zlib.crc32(np.ascontiguousarray(lab).view(np.uint8)))
    hit = _COMPONENTS.get(mesh)
    if hit is None or hit[0] != key:
        hit = _COMPONENTS[mesh] = (key, _label_components(mesh))
    return hit[1]


def _label_components(mesh: Mesh) -> np.ndarray:
    f = mesh.n_faces
    lab = mesh.face_labels if mesh.face_labels is not None else np.zeros(f, dtype=np.int64)
    p = mesh.face_adjacency
    keep = (lab[p[:, 0]] == lab[p[:, 1]]) & (lab[p[:, 0]] > 0)
    p = p[keep]
    g = sparse.coo_matrix((np.ones(len(p), dtype=np.int8), (p[:, 0], p[:, 1])), shape=(f, f))
    _, comp = csgraph.connected_components(g, directed=False)
    comp = comp.astype(np.int64)
    comp[lab <= 0] = -1
    return comp


def _groups(keys: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """keys : (N,) int -> per distinct key, ascending: (key, its ascending positions (K,) int64 in keys), what
    `[(v, np.flatnonzero(keys == v)) for v in np.unique(keys)]` gives, in one sort instead of one pass over
    `keys` per key (that pass made the per-image loops quadratic in the survey's area)."""
    keys = np.asarray(keys)
    if keys.size == 0:
        return []
    order = np.argsort(keys, kind="stable")
    cuts = np.flatnonzero(np.r_[True, keys[order][1:] != keys[order][:-1], True])
    return [(keys[order[a]], order[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]


def _sample(ids: np.ndarray, k: int) -> np.ndarray:
    if len(ids) <= k:
        return ids
    return ids[np.linspace(0, len(ids) - 1, k).round().astype(np.int64)]


def claim_facets(mesh: Mesh, caster: RayCaster, cameras: Mapping[int, Camera], dets: Detections2D,
                 params: ConsensusParams, comp: np.ndarray | None = None,
                 progress: Callable[[float], None] | None = None) -> sparse.csr_matrix:
    """(N, F) binary csr: facets each detection claims (step 1 of the module docstring)."""
    n, f = len(dets), mesh.n_faces
    if comp is None:
        comp = label_components(mesh)
    offs = grid_offsets(params.grid, params.inset)
    fid, _, _ = cast_box_samples(caster, cameras, dets, offs, want_points=False)
    in_ell = ((offs - 0.5) / 0.5) ** 2
    in_ell = in_ell.sum(axis=1) <= params.ellipse_scale ** 2
    labels = mesh.face_labels if mesh.face_labels is not None else np.zeros(f, dtype=np.int64)
    safe = np.where(fid >= 0, fid, 0)
    seed_ok = (fid >= 0) & (labels[safe] == dets.class_ids[:, None]) & in_ell[None, :]
    # Detections of a class no facet carries (or any class, on an unlabelled mesh) claim by geometry.
    by_geometry = ~np.isin(dets.class_ids, np.unique(labels[labels > 0]))
    geo_seeds = (fid >= 0) & in_ell[None, :] & by_geometry[:, None]
    facet_size = float(np.sqrt(2.0 * np.median(mesh.face_areas))) if by_geometry.any() else 0.0
    # Faces grouped by component, for region growing.
    labelled = np.flatnonzero(comp >= 0)
    order = labelled[np.argsort(comp[labelled], kind="stable")]
    comp_sorted = comp[order]
    cents = mesh.face_centroids
    rows, cols = [], []
    groups = _groups(dets.image_ids)
    for k_img, (image_id, idx) in enumerate(groups):
        cam = cameras.get(int(image_id))
        if cam is None:
            continue
        for i in idx[by_geometry[idx]]:
            got = _geometry_claim(mesh, cam, dets.boxes[i], np.unique(fid[i][geo_seeds[i]]), params.ellipse_scale,
                                  facet_size)
            rows.append(np.full(len(got), i, dtype=np.int64))
            cols.append(got)
        det_comps = [np.unique(comp[fid[i][seed_ok[i]]]) for i in idx]
        all_comps = np.unique(np.concatenate(det_comps)) if det_comps else np.zeros(0, np.int64)
        if all_comps.size == 0:
            continue
        lo = np.searchsorted(comp_sorted, all_comps, "left")
        hi = np.searchsorted(comp_sorted, all_comps, "right")
        cand = np.concatenate([order[a:b] for a, b in zip(lo, hi)])
        px = cam.project(cents[cand])
        # cand holds each component's facets contiguously, in the order of all_comps
        clen = hi - lo
        cstart = np.r_[0, np.cumsum(clen)[:-1]]
        for i, dc in zip(idx, det_comps):
            if dc.size == 0:
                continue
            b = dets.boxes[i]
            c = 0.5 * (b[:2] + b[2:])
            h = np.maximum(0.5 * (b[2:] - b[:2]), 1e-6) * params.ellipse_scale
            ks = np.searchsorted(all_comps, dc)
            if len(ks) == 1:
                sel = slice(int(cstart[ks[0]]), int(cstart[ks[0]] + clen[ks[0]]))
            else:
                sel = np.concatenate([np.arange(cstart[k], cstart[k] + clen[k]) for k in ks])
            inside = in_claim_region(px[sel], b, c, h, border_cut(b, cam, params.border_px),
                                     params.border_reach)
            got = np.concatenate([cand[sel][inside], fid[i][seed_ok[i]]])  # duplicates summed below
            rows.append(np.full(len(got), i, dtype=np.int64))
            cols.append(got)
        if progress is not None and (k_img % 32 == 0):
            progress((k_img + 1) / len(groups))
    if not rows:
        return sparse.csr_matrix((n, f), dtype=np.float32)
    r, c = np.concatenate(rows), np.concatenate(cols)
    out = sparse.csr_matrix((np.ones(len(r), dtype=np.float32), (r, c)), shape=(n, f))
    out.sum_duplicates()
    out.data[:] = 1.0
    return out


def border_cut(box: np.ndarray, cam: Camera, margin: float) -> np.ndarray:
    """(4,) bool: which sides (x0, y0, x1, y1) of the pixel box lie within `margin` px of the image edge
    (the detector saw only the part of the colony inside the frame)."""
    return np.array([box[0] <= margin, box[1] <= margin, box[2] >= cam.width - margin,
                     box[3] >= cam.height - margin])


def in_claim_region(px: np.ndarray, box: np.ndarray, centre: np.ndarray, half: np.ndarray, cut: np.ndarray,
                    reach: float) -> np.ndarray:
    """(K,) bool: pixels px (K, 2) inside the claim region of a box: its inscribed ellipse (centre (2,),
    half axes half (2,)), stretched beyond each side in `cut` (4,) by `reach` x the box's longer side
    (a stadium: the box's full width runs up to the image border and on past it, then the ellipse closes).
    A colony cut by the image border goes on outside the frame; the claim follows its same-label facets
    there instead of stopping at the border, where a view that sees only the colony's edge would make it
    a sliver. NaN pixels (behind the camera) are outside."""
    off = np.asarray(px, dtype=np.float64) - centre
    if reach > 0 and cut.any():
        ext = reach * float(np.max(box[2:] - box[:2]))
        for axis in (0, 1):
            if cut[axis]:  # the low side (x0 or y0) touches the border
                off[:, axis] = np.where(off[:, axis] < 0, np.minimum(off[:, axis] + ext, 0.0), off[:, axis])
            if cut[2 + axis]:
                off[:, axis] = np.where(off[:, axis] > 0, np.maximum(off[:, axis] - ext, 0.0), off[:, axis])
    with np.errstate(invalid="ignore"):
        q = off / half
        return (q * q).sum(axis=1) <= 1.0


def _geometry_claim(mesh: Mesh, cam: Camera, box: np.ndarray, seeds: np.ndarray, ellipse_scale: float,
                    facet_size: float) -> np.ndarray:
    """(K,) int64 facets a detection claims without facet labels: the edge-connected region of facets
    whose centroid projects into the box's ellipse that holds its seed hits (seeds : (S,) int64 facets
    hit inside the ellipse). Candidates are the facets in the seeds' aabb padded by a tenth of its
    diagonal and two facet sizes (typical edge length; the ellipse's cone reaches every depth, the region
    stays near the hits)."""
    if seeds.size == 0:
        return seeds

    cen = mesh.face_centroids
    lo, hi = cen[seeds].min(axis=0), cen[seeds].max(axis=0)
    pad = 0.1 * float(np.linalg.norm(hi - lo)) + 2.0 * facet_size
    cand = faces_in_box(mesh, np.r_[lo - pad, hi + pad], None)
    c = 0.5 * (box[:2] + box[2:])
    h = np.maximum(0.5 * (box[2:] - box[:2]), 1e-6) * ellipse_scale
    with np.errstate(invalid="ignore"):
        q = (cam.project(cen[cand]) - c) / h
        inside = (q * q).sum(axis=1) <= 1.0
    region = np.union1d(cand[inside], seeds)
    n, lab = mesh.component_labels(region)
    if n > 1:
        region = region[np.isin(lab, lab[np.searchsorted(region, seeds)])]
    return region


def _in_frame_fraction(mesh: Mesh, cameras: Mapping[int, Camera], claims: sparse.csr_matrix,
                       dets: Detections2D, pi: np.ndarray, pj: np.ndarray, k: int) -> np.ndarray:
    """For pairs (pi, pj): fraction of det pi's claim (k samples) that projects into det pj's image."""
    if len(pi) == 0:
        return np.zeros(0)
    # Each (claim, image) pair once: a claim shares facets with several detections of one image.
    uimg, img_idx = np.unique(dets.image_ids[pj], return_inverse=True)
    key, inv = np.unique(pi.astype(np.int64) * len(uimg) + img_idx, return_inverse=True)
    pi, img_j = key // len(uimg), uimg[key % len(uimg)]
    out = np.zeros(len(pi))
    cents = mesh.face_centroids
    samples = [None] * claims.shape[0]
    for i in np.unique(pi):
        samples[i] = _sample(claims.indices[claims.indptr[i]:claims.indptr[i + 1]], k)
    for image_id, sel in _groups(img_j):
        cam = cameras[int(image_id)]
        s_lists = [samples[i] for i in pi[sel]]
        lens = np.array([len(s) for s in s_lists])
        if lens.sum() == 0:
            continue
        pts = cents[np.concatenate(s_lists)]
        ok = cam.in_image(cam.project(pts)).astype(np.float64)
        sums = np.add.reduceat(ok, np.r_[0, np.cumsum(lens)[:-1]]) if len(ok) else np.zeros(len(sel))
        sums = np.where(lens > 0, sums, 0.0)
        out[sel] = sums / np.maximum(lens, 1)
    return out[inv]


def associate(mesh: Mesh, cameras: Mapping[int, Camera], dets: Detections2D, claims: sparse.csr_matrix,
              params: ConsensusParams) -> np.ndarray:
    """(N,) int64 cluster label per detection (step 2); detections without claims get their own label."""
    n = len(dets)
    shared = (claims @ claims.T).tocoo()
    i, j, s = shared.row, shared.col, shared.data
    sizes = np.diff(claims.indptr).astype(np.float64)
    pair = (i < j) & (dets.class_ids[i] == dets.class_ids[j])
    one_view = pair & (dets.image_ids[i] == dets.image_ids[j])
    # Two boxes of one image join when their claims are nearly the same facets (one colony boxed twice).
    with np.errstate(invalid="ignore", divide="ignore"):
        jac = s / (sizes[i] + sizes[j] - s)
    twin = one_view & (jac >= params.same_view_iou)
    ti, tj = i[twin], j[twin]
    keep = pair & ~one_view
    i, j, s = i[keep], j[keep], s[keep]
    if len(i):
        fi = _in_frame_fraction(mesh, cameras, claims, dets, i, j, params.n_samples)
        fj = _in_frame_fraction(mesh, cameras, claims, dets, j, i, params.n_samples)
        den = np.maximum(np.minimum(sizes[i] * fi, sizes[j] * fj), 1.0)
        ratio = s / den
        link = ratio >= params.min_share
        i, j, ratio = i[link], j[link], ratio[link]
    else:
        ratio = np.zeros(0)
    if not params.one_per_view:
        g = sparse.coo_matrix((np.ones(len(i) + len(ti), dtype=np.int8), (np.r_[i, ti], np.r_[j, tj])), shape=(n, n))
        _, lab = csgraph.connected_components(g, directed=False)
        return lab.astype(np.int64)
    return _constrained_union(n, dets.image_ids, i, j, ratio, twins=(ti, tj))


def _constrained_union(n: int, image_ids: np.ndarray, i: np.ndarray, j: np.ndarray, w: np.ndarray,
                       twins: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Agglomerate detections along links, strongest first, never putting two detections of one image
    into one cluster (two boxes in one view are two colonies: touching same-class neighbours share a
    label component and overlap in the other views, so plain union-find chains them together).
    twins: (ti, tj) pairs of detections of one image joined before any link (one colony boxed twice);
    each such group then counts as one detection of its image."""
    parent = np.arange(n)
    if twins is not None and len(twins[0]):
        g = sparse.coo_matrix((np.ones(len(twins[0]), dtype=np.int8), twins), shape=(n, n))
        _, grp = csgraph.connected_components(g, directed=False)
        first = np.full(grp.max() + 1, n)
        np.minimum.at(first, grp, np.arange(n))
        parent = first[grp]
    imgs: dict[int, set] = {k: {int(image_ids[k])} for k in range(n) if parent[k] == k}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for k in np.lexsort((j, i, -w)):
        a, b = find(int(i[k])), find(int(j[k]))
        if a == b:
            continue
        sa, sb = imgs[a], imgs[b]
        if len(sa) < len(sb):
            a, b, sa, sb = b, a, sb, sa
        if not sa.isdisjoint(sb):
            continue
        parent[b] = a
        sa |= sb
        del imgs[b]
    return np.array([find(k) for k in range(n)], dtype=np.int64)


def seen_views(caster: RayCaster, cameras: Mapping[int, Camera], image_ids: np.ndarray,
               face_sets: list[np.ndarray], k: int = 16, frac: float = 0.5, prefilter: bool = True
               ) -> sparse.csr_matrix:
    """(M, n_images) bool csr: image b sees colony m (>= frac of k sampled facet centroids in frame and
    unoccluded). Columns follow `image_ids`. `prefilter` (the same result, faster): project only the
    colonies whose samples' bounding sphere meets the camera's view cone (core/cameras/view_cone.py)."""
    mesh = caster.mesh
    samples = [_sample(fs, k) for fs in face_sets]
    lens = np.array([len(s) for s in samples])
    if lens.sum() == 0:
        return sparse.csr_matrix((len(face_sets), len(image_ids)), dtype=bool)
    owner = np.repeat(np.arange(len(samples)), lens)
    # Lift points a hair along the facet normal so the facet itself does not occlude its centroid.
    sid = np.concatenate(samples)
    pts = mesh.face_centroids[sid] + mesh.face_normals[sid] * (1e-4 * caster.scale)
    # Only colonies whose samples' bounding sphere meets the camera's view cone can be in frame: the exact
    # test runs on their samples alone (points are tested one by one, so the result is the same).
    center = np.stack([np.bincount(owner, pts[:, j], len(samples)) for j in range(3)], 1) / np.maximum(lens, 1)[:, None]
    radius = np.zeros(len(samples))
    np.maximum.at(radius, owner, np.linalg.norm(pts - center[owner], axis=1))
    half_angles: dict[int, float] = {}
    rows, cols = [], []
    for col, image_id in enumerate(image_ids):
        cam = cameras.get(int(image_id))
        if cam is None:
            continue
        cnt = np.zeros(len(samples))
        if prefilter and frac > 0:  # frac 0 counts colonies with no sample in frame too: every colony is tested
            key = id(cam.intrinsics)
            if key not in half_angles:
                half_angles[key] = intrinsics_half_angle(cam.intrinsics)
            near = may_image_spheres(view_cone(cam, half_angles[key]), center, radius)
            idx = np.flatnonzero(near[owner])
        else:
            idx = np.arange(len(pts))
        if idx.size:
            vis = caster.visible(cam, pts[idx]).astype(np.float64)
            cnt += np.bincount(owner[idx], weights=vis, minlength=len(samples))
        hit = np.flatnonzero(cnt >= frac * np.maximum(lens, 1))
        rows.append(hit)
        cols.append(np.full(len(hit), col))
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    return sparse.csr_matrix((np.ones(len(r), dtype=bool), (r, c)), shape=(len(face_sets), len(image_ids)))


def _member_comp_counts(claims: sparse.csr_matrix, members: np.ndarray, faces: np.ndarray, lab: np.ndarray,
                        n_comp: int) -> np.ndarray:
    """(D, C) int64: how many facets of component c (labels `lab` over the sorted `faces`) member d claims."""
    out = np.zeros((len(members), n_comp), dtype=np.int64)
    if faces.size == 0:
        return out
    for r, m in enumerate(members):
        cl = claims.indices[claims.indptr[m]:claims.indptr[m + 1]]
        pos = np.minimum(np.searchsorted(faces, cl), faces.size - 1)
        hit = faces[pos] == cl
        out[r] = np.bincount(lab[pos[hit]], minlength=n_comp)
    return out


def _group_components(sup: np.ndarray, apart: np.ndarray | None = None) -> np.ndarray:
    """Regroup a cluster's edge-connected components into colonies: two components belong together when
    most of the detections that claim either claim both (a colony built of separate parts is seen whole
    by each view; two colonies chained by one bad detection are not). sup: (D, C) bool member claims
    component; apart: (C, C) bool pairs the views keep apart (core/lifting/apart.py), or None; returns
    (C,) group label.

    With `apart`, links join groups strongest first (share of the smaller component's claimers that claim
    both) and never join two groups holding a pair kept apart: a chain through a small bled patch between
    two mounds must not undo what the views said about them."""
    c = sup.shape[1]
    if c == 1:
        return np.zeros(1, dtype=np.int64)
    inter = sup.T.astype(np.int64) @ sup.astype(np.int64)
    cnt = np.diag(inter)
    small = np.minimum(cnt[:, None], cnt[None, :])
    link = (inter >= 0.5 * np.maximum(small, 1)) & (small > 0)
    if apart is None or not apart.any():
        _, lab = csgraph.connected_components(sparse.csr_matrix(link), directed=False)
        return lab.astype(np.int64)
    a, b = np.nonzero(np.triu(link, 1))
    strength = inter[a, b] / np.maximum(small[a, b], 1)
    group = np.arange(c)
    for k in np.lexsort((b, a, -strength)):
        ga, gb = group[a[k]], group[b[k]]
        if ga == gb or apart[np.ix_(group == ga, group == gb)].any():
            continue
        group[group == gb] = ga
    _, lab = np.unique(group, return_inverse=True)
    return lab.astype(np.int64)


def _lone_and_dropped(caster: RayCaster, cameras: Mapping[int, Camera], scope: np.ndarray, det_images: np.ndarray,
                      det_cluster: np.ndarray, r: np.ndarray, c: np.ndarray, n_clusters: int,
                      params: ConsensusParams) -> np.ndarray:
    """(n_clusters,) bool: clusters of one image's detections that the view test (step 4) will drop, seen
    by more views than `min_view_ratio` allows one detection. Such a lone box must not take part in the
    facet contest: its facets all have relative vote 1, so it wins every facet a colony's many views voted
    for with less than all of them (a box over one part of a colony, or a neighbour's edge), and the
    facets go with it when it is dropped. det_images, det_cluster : (D,) image and cluster of each
    detection with a claim; r, c : (V,) cluster and facet of each kept vote; scope : (B,) image ids."""
    first = np.full(n_clusters, -1, dtype=np.int64)
    n_img = np.zeros(n_clusters, dtype=np.int64)
    for k, rows in _groups(det_cluster):
        imgs = np.unique(det_images[rows])
        n_img[k], first[k] = len(imgs), imgs[0]
    lone = np.flatnonzero(n_img == 1)
    out = np.zeros(n_clusters, dtype=bool)
    if lone.size == 0:
        return out
    o = np.argsort(r, kind="stable")
    bounds = np.searchsorted(r[o], np.arange(n_clusters + 1))
    seen = seen_views(caster, cameras, scope, [c[o][bounds[k]:bounds[k + 1]] for k in lone], k=params.n_samples).tocsr()
    col_of = {int(v): j for j, v in enumerate(scope)}
    for m, k in enumerate(lone):
        views = set(seen.indices[seen.indptr[m]:seen.indptr[m + 1]].tolist()) | {col_of.get(int(first[k]), -1)}
        out[k] = 1.0 / max(len(views - {-1}), 1) < params.min_view_ratio
    return out


def _contradicted(claims: sparse.csr_matrix, dets: Detections2D, pre: list) -> np.ndarray:
    """(M,) bool: a detection of another image that does not support colony m claims at least a quarter of
    its facets (another view boxed the place and it went to a different colony or class)."""
    m = len(pre)
    if m == 0:
        return np.zeros(0, dtype=bool)
    rows = np.concatenate([p[1] for p in pre])
    cols = np.repeat(np.arange(m), [len(p[1]) for p in pre])
    member = sparse.csr_matrix((np.ones(len(rows), dtype=np.float32), (rows, cols)), shape=(claims.shape[1], m))
    overlap = (claims @ member).tocoo()
    out = np.zeros(m, dtype=bool)
    for k in range(m):
        sel = overlap.col == k
        d, v = overlap.row[sel], overlap.data[sel]
        imgs = set(dets.image_ids[pre[k][2]].tolist())
        other = ~np.isin(d, pre[k][2]) & ~np.isin(dets.image_ids[d], list(imgs))
        out[k] = bool((v[other] >= 0.25 * len(pre[k][1])).any())
    return out


def consensus_colonies(mesh: Mesh, caster: RayCaster, cameras: Mapping[int, Camera], dets: Detections2D,
                       params: ConsensusParams | None = None, scope_image_ids=None,
                       progress: Callable[[float, str], None] | None = None,
                       should_cancel: Callable[[], bool] | None = None, up=None,
                       claims: sparse.csr_matrix | None = None) -> list[ConsensusColony]:
    """Run steps 1-4 of the module docstring. scope_image_ids: images that could have produced
    detections (default: every image with a camera among `cameras`). up: (3,) the survey's up direction
    for `trim_rings` (None: +z). claims: (N, F) csr, step 1 already done over the rows of `dets` as given
    (computed in parts, core/lifting/claim_parts.py); None: claimed here.

    The result depends on the set of detections only: they are processed in `content_order` (every
    index tie-break below, link order, cluster numbering, contested facets, follows it), and each
    colony's detection_indices refer to rows of `dets` as given, sorted.
    """
    perm = content_order(dets, cameras)
    found = _consensus(mesh, caster, cameras, dets.subset(perm), params or ConsensusParams(), scope_image_ids,
                       progress, should_cancel, np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up),
                       None if claims is None else claims[perm])
    for c in found:
        rows = perm[c.detection_indices]
        o = np.argsort(rows)
        c.detection_indices, c.image_ids = rows[o], c.image_ids[o]
    return found


def _consensus(mesh: Mesh, caster: RayCaster, cameras: Mapping[int, Camera], dets: Detections2D,
               params: ConsensusParams, scope_image_ids, progress, should_cancel, up: np.ndarray,
               claims: sparse.csr_matrix | None = None) -> list[ConsensusColony]:
    prog = progress or (lambda f, s: None)
    cancel = should_cancel or (lambda: False)

    n = len(dets)
    if n == 0:
        return []
    if claims is None:
        claims = claim_facets(mesh, caster, cameras, dets, params, label_components(mesh),
                              progress=lambda f: prog(0.5 * f, "claims"))
    elif claims.shape != (n, mesh.n_faces):
        raise ValueError(f"claims of shape {claims.shape} for {n} detections on {mesh.n_faces} facets")
    if cancel():
        raise Cancelled()
    prog(0.5, "associate")
    lab = associate(mesh, cameras, dets, claims, params)
    if cancel():
        raise Cancelled()
    prog(0.7, "facets")
    if claims.nnz == 0:  # no detection claimed a facet (every ray missed): nothing to group
        prog(1.0, "consensus done")
        return []
    sizes = np.diff(claims.indptr)
    has = sizes > 0
    # cluster x facet vote counts
    uniq, clu = np.unique(lab[has], return_inverse=True)
    det_rows = np.flatnonzero(has)
    a = sparse.csr_matrix((np.ones(len(det_rows), dtype=np.float32), (clu, det_rows)), shape=(len(uniq), n))
    votes = (a @ claims).tocsr()
    votes.sum_duplicates()
    vmax = votes.max(axis=1).toarray().ravel()
    vc = votes.tocoo()
    rel = vc.data / np.maximum(vmax[vc.row], 1)
    keep = rel >= params.facet_vote
    r, c, rel, nv = vc.row[keep], vc.col[keep], rel[keep], vc.data[keep]
    raw_count = np.bincount(r, minlength=len(uniq))
    scope = np.unique(dets.image_ids) if scope_image_ids is None else np.asarray(sorted(scope_image_ids), dtype=np.int64)
    scope = np.array([i for i in scope if int(i) in cameras], dtype=np.int64)
    if params.lone_yield and not params.keep_single_view:
        doomed = _lone_and_dropped(caster, cameras, scope, dets.image_ids[det_rows], clu, r, c, len(uniq), params)
        r, c, rel, nv = r[~doomed[r]], c[~doomed[r]], rel[~doomed[r]], nv[~doomed[r]]
    # A facet claimed by several clusters goes to its highest relative vote; ties go to the cluster with
    # more votes for it (a lone duplicate box must not take a colony's facets from its 9 views), then the
    # lowest cluster.
    o = np.lexsort((r, -nv, -rel, c))
    r, c = r[o], c[o]
    first = np.r_[True, c[1:] != c[:-1]]
    r, c = r[first], c[first]
    o = np.argsort(r, kind="stable")
    r, c = r[o], c[o]
    bounds = np.searchsorted(r, np.arange(len(uniq) + 1))
    # A cluster that lost most of its facets to stronger clusters is a fragment or duplicate of them
    # (a split box, a union box of two neighbours, a detection the one-per-view rule kept out).
    absorbed = np.diff(bounds) < params.min_kept * raw_count
    clu_of_det = np.full(n, -1, dtype=np.int64)
    clu_of_det[det_rows] = clu
    members_sorted = np.argsort(clu_of_det, kind="stable")
    mcl = clu_of_det[members_sorted]
    pre: list[tuple[int, np.ndarray, np.ndarray]] = []
    claims_csc = None  # column-compressed claims, made when the first cluster asks the views about its parts
    for k in range(len(uniq)):
        faces = np.sort(c[bounds[k]:bounds[k + 1]])
        if faces.size < params.min_faces or absorbed[k]:
            continue
        members = members_sorted[np.searchsorted(mcl, k, "left"):np.searchsorted(mcl, k, "right")]
        n_comp, clab = mesh.component_labels(faces)
        counts = _member_comp_counts(claims, members, faces, clab, n_comp)
        apart = None
        if params.apart_views > 0 and n_comp > 1:
            if claims_csc is None:
                claims_csc = claims.tocsc()
            apart = parts_kept_apart(claims_csc, dets.class_ids, dets.image_ids, int(dets.class_ids[members[0]]),
                                     faces, clab, n_comp, params.apart_views, params.apart_ratio, params.apart_hold)
        glab = _group_components(counts > 0, apart)
        for g in np.unique(glab):
            in_g = glab == g
            cf = trim_to_relief(mesh, faces[in_g[clab]], up, params.trim_height, params.trim_flat, params.trim_rings)
            if cf.size < params.min_faces:
                continue
            # support: members with at least a quarter of their claim inside this colony
            inside = counts[:, in_g].sum(axis=1)
            sup = members[inside >= 0.25 * np.maximum(sizes[members], 1)]
            if sup.size == 0:
                continue
            pre.append((int(dets.class_ids[sup[0]]), cf, sup))
    if cancel():
        raise Cancelled()
    prog(0.85, "view consensus")
    seen = seen_views(caster, cameras, scope, [p[1] for p in pre], k=params.n_samples).tocsr()
    col_of = {int(v): k for k, v in enumerate(scope)}
    contradicted = _contradicted(claims, dets, pre) if params.keep_single_view else None
    out: list[ConsensusColony] = []
    for m, (cls, cf, sup) in enumerate(pre):
        det_imgs = np.unique(dets.image_ids[sup])
        seen_cols = set(seen.indices[seen.indptr[m]:seen.indptr[m + 1]].tolist())
        seen_cols |= {col_of[int(i)] for i in det_imgs if int(i) in col_of}
        n_seen, n_det = max(len(seen_cols), 1), len(det_imgs)
        ratio = min(1.0, n_det / n_seen)
        if ratio < params.min_view_ratio and not (n_det == 1 and contradicted is not None and not contradicted[m]):
            continue
        out.append(ConsensusColony(class_id=cls, face_ids=cf, box=faces_aabb(mesh, cf), detection_indices=np.sort(sup),
                                   image_ids=dets.image_ids[np.sort(sup)], score=float(dets.scores[sup].mean() * ratio),
                                   n_seen=n_seen, n_detected=n_det))
    prog(1.0, "consensus done")
    return out
