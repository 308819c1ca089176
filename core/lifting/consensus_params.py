"""The consensus method's parameters, declared once (core/params.py): core/lifting/consensus.py uses them, the
CLI's `--param NAME=VALUE`, a job's `params.consensus` and the web page's form read their annotations. Kept
apart from the method so that reading them imports no raycaster."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Mapping

from annotated_types import Ge, Gt, Le

from core.params import Doc, params_from_dict


@dataclass
class ConsensusParams:
    """The consensus method's parameters, each with its range and meaning (core/params.py: the CLI's `--param`,
    a job's `params.consensus` and the web page's form all read these annotations)."""

    grid: Annotated[int, Ge(1), Le(256), Doc("claim rays per box side")] = 16
    inset: Annotated[float, Ge(0.0), Le(0.5), Doc("grid inset into the box (fraction of its size)")] = 0.05
    ellipse_scale: Annotated[float, Gt(0.0), Doc("claim ellipse relative to the box's inscribed ellipse")] = 1.0
    min_share: Annotated[float, Ge(0.0), Doc(
        "link two views' detections when shared facets / min(in-frame claims) >= this")] = 0.5
    facet_vote: Annotated[float, Ge(0.0), Le(1.0), Doc(
        "a cluster keeps the facets with >= this fraction of its best facet's votes")] = 0.34
    min_faces: Annotated[int, Ge(1), Doc("smallest colony (facets)")] = 3
    min_view_ratio: Annotated[float, Ge(0.0), Le(1.0), Doc(
        "drop a colony detected in fewer than this fraction of the views that see it")] = 0.34
    n_samples: Annotated[int, Ge(1), Le(4096), Doc(
        "sampled facets per claim / colony for the in-frame and visibility tests")] = 16
    one_per_view: Annotated[bool, Doc(
        "never join two detections of one image (except same_view_iou twins)")] = True
    min_kept: Annotated[float, Ge(0.0), Le(1.0), Doc(
        "drop a cluster that kept less than this fraction of its voted facets")] = 0.0
    same_view_iou: Annotated[float, Gt(0.0), Doc(
        "join two boxes of one image whose claims overlap by Jaccard >= this (> 1: never)")] = 0.6
    keep_single_view: Annotated[bool, Doc(
        "keep a colony detected in one view only when nothing contradicts it")] = False
    border_px: Annotated[float, Ge(0.0), Doc(
        "a box side within this many pixels of the image edge is cut by the border")] = 2.0
    border_reach: Annotated[float, Ge(0.0), Doc(
        "beyond a border-cut side the claim follows the colony's same-label facets out of frame for this "
        "x the box's longer side (0: stop at the ellipse)")] = 3.0
    trim_rings: Annotated[int, Ge(0), Le(64), Doc(
        "peel low flat facets (substrate the labels bled onto) from a colony's outline, at most this many "
        "rings (0: off)")] = 8
    trim_height: Annotated[float, Ge(0.0), Doc(
        "low: less than this x the typical facet edge above the ground (median of nearby substrate facets)")] = 0.5
    trim_flat: Annotated[float, Ge(0.0), Le(1.0), Doc(
        "flat: facet normal . up >= this (cosine)")] = 0.9
    lone_yield: Annotated[bool, Doc(
        "a cluster of one image's boxes that the view test will drop takes no facets from the others")] = True
    apart_views: Annotated[int, Ge(0), Doc(
        "keep two parts of a cluster apart when at least this many images boxed them separately "
        "(core/lifting/apart.py; 0: off)")] = 2
    apart_ratio: Annotated[float, Ge(0.0), Doc(
        "keep them apart only when those images are >= this x the images with one box holding both")] = 0.2
    apart_hold: Annotated[float, Gt(0.0), Le(1.0), Doc(
        "a box holds a part when it claims >= this fraction of its facets (and lacks it below half that)")] = 0.6


def consensus_params_from_dict(values: Mapping[str, object], source: str = "params.consensus") -> ConsensusParams:
    """ConsensusParams from {field name: value}, every field optional. Values are JSON values (int, float,
    bool) or strings as typed on a command line ("0.8", "true"). An unknown name, a value of the wrong
    type or out of range raises InputError(source, name, problem)."""
    return params_from_dict(ConsensusParams, values, source, "consensus parameter")
