"""What one image says about two parts of a cluster: one colony or two (cannot-link evidence).

A consensus cluster's facets are split into edge-connected components, and components that most of the
cluster's detections claim together are regrouped into one colony (a colony built of separate parts is
seen whole by each view). Two touching colonies of one class are claimed together just as often: a box's
claim grows over every same-label facet inside its ellipse, and a neighbour intrudes there. The views tell
the two cases apart by the boundary: where an image boxed the two parts separately (one detection holds
most of part A and little of B, another detection of the same image most of B and little of A) and no
detection of that image holds both, that image says "two colonies". Counting such images against those
where one detection holds both parts gives the evidence `consensus` uses to keep two components apart
when it regroups them (`apart_views`, `apart_ratio`, `apart_hold` in ConsensusParams).

"Holds" is measured on the component: the fraction of its facets the detection claims, so a small part
beside a large one counts as much as the large one. A view that sees only a part's edge holds less than
`hold` of it and gives no evidence either way.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse


def view_evidence(counts: np.ndarray, image_ids: np.ndarray, comp_sizes: np.ndarray,
                  hold: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pair of components, the images that saw them as two colonies and as one.

    counts : (D, C) int facets of component c that detection d claims, for every detection of the
    cluster's class that claims any of its facets (members of other clusters included);
    image_ids : (D,) int image of each detection; comp_sizes : (C,) int facets per component;
    hold : a detection holds a component when it claims >= this fraction of its facets, and lacks it
    below half that.
    Returns (apart (C, C) int64, whole (C, C) int64), both symmetric with a zero diagonal: apart[a, b]
    counts the images with a detection holding a and lacking b and another holding b and lacking a, and
    none holding both; whole[a, b] the images with a detection holding both.
    """
    c = counts.shape[1]
    apart = np.zeros((c, c), dtype=np.int64)
    whole = np.zeros((c, c), dtype=np.int64)
    if c < 2 or counts.shape[0] == 0:
        return apart, whole
    frac = counts / np.maximum(comp_sizes, 1)[None, :]
    holds = (frac >= hold).astype(np.int64)
    lacks = (frac < 0.5 * hold).astype(np.int64)
    order = np.argsort(image_ids, kind="stable")
    cuts = np.flatnonzero(np.r_[True, image_ids[order][1:] != image_ids[order][:-1], True])
    for a, b in zip(cuts[:-1], cuts[1:]):
        rows = order[a:b]
        h, lk = holds[rows], lacks[rows]
        both = (h.T @ h) > 0
        one = (h.T @ lk) > 0  # one[a, b]: some detection holds a and lacks b
        apart += (one & one.T & ~both)
        whole += both
    np.fill_diagonal(apart, 0)
    np.fill_diagonal(whole, 0)
    return apart, whole


def kept_apart(apart: np.ndarray, whole: np.ndarray, min_views: int, ratio: float) -> np.ndarray:
    """(C, C) bool: pairs of components the views keep apart: at least `min_views` images saw them as two
    colonies and at least `ratio` x as many as saw them as one (min_views 0: none kept apart).
    apart, whole : (C, C) int from `view_evidence`."""
    if min_views <= 0:
        return np.zeros(apart.shape, dtype=bool)
    return (apart >= min_views) & (apart >= ratio * whole)


def cluster_detection_counts(claims_csc: sparse.csc_matrix, class_ids: np.ndarray, cls: int, faces: np.ndarray,
                             lab: np.ndarray, n_comp: int) -> tuple[np.ndarray, np.ndarray]:
    """Every detection of class `cls` that claims any of a cluster's facets, and how many of each component.

    claims_csc : (N, F) the claims, column-compressed; class_ids : (N,) int; faces : (K,) int64 sorted
    cluster facets; lab : (K,) int component of each facet. Returns (detections (R,) int64, counts (R, C)
    int64)."""
    sub = claims_csc[:, faces].tocoo()
    ok = class_ids[sub.row] == cls
    rows, cols = sub.row[ok], lab[sub.col[ok]]
    dets, r = np.unique(rows, return_inverse=True)
    counts = np.zeros((len(dets), n_comp), dtype=np.int64)
    np.add.at(counts, (r, cols), 1)
    return dets.astype(np.int64), counts


def parts_kept_apart(claims_csc: sparse.csc_matrix, class_ids: np.ndarray, image_ids: np.ndarray, cls: int,
                     faces: np.ndarray, lab: np.ndarray, n_comp: int, min_views: int, ratio: float,
                     hold: float) -> np.ndarray:
    """(C, C) bool: which of a cluster's components the views keep apart (`view_evidence` over every
    detection of class `cls` claiming its facets, then `kept_apart`). claims_csc : (N, F); class_ids,
    image_ids : (N,) int; faces : (K,) int64 sorted cluster facets; lab : (K,) int component per facet."""
    dets, counts = cluster_detection_counts(claims_csc, class_ids, cls, faces, lab, n_comp)
    apart, whole = view_evidence(counts, image_ids[dets], np.bincount(lab, minlength=n_comp), hold)
    return kept_apart(apart, whole, min_views, ratio)
