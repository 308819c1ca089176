"""`generate_survey`: build a synthetic reef, plan and render the survey, write the folder and its truth.

Layout (docs/interfaces.md): mesh.ply, cameras.xml, images/*.jpg, annotations.json, split.json,
truth/{face_labels.npy, face_colony.npy, colonies.json}, plus truth/synth.json (config, seed, statistics,
chunk transform), truth/true_poses.json (the poses the images were rendered with, world frame) and, with
`markers`, truth/markers.json (core/synth/targets.py; the targets are in cameras.xml too).

Determinism: every random component draws from its own generator seeded by (seed, component, plot or
image), JPEG quality is fixed, JSON is written with sorted keys and no timestamps.
"""
from __future__ import annotations

import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.cameras import Camera
from core.mesh import Mesh
from core.raycast import RayCaster
from core.synth import colonies as colmod
from core.synth.assembly import MeshParts
from core.synth.labels import noisy_labels
from core.synth import sfm as sfmmod
from core.synth.distractors import patch_lut, place_distractors
from core.synth.presets import SynthConfig, preset, sfm_settings
from core.synth.render import Renderer, encode_jpeg, face_appearance, instance_boxes
from core.synth.survey_plan import (chunk_transform, footprint, gopro_intrinsics, lawnmower, oblique_strip,
                                    perturb_poses, readout_motion)
from core.synth.targets import place_targets, with_targets
from core.synth.terrain import make_terrain
from core.synth.truth import colony_records
from core.vocabulary import Vocabulary
from core.io.mesh import save_mesh
from core.io.metashape import write_metashape_xml

# component keys of the per-component random generators
(_TERRAIN, _COLONIES, _CAMERAS, _LABELS, _APPEAR, _RENDER, _CHUNK, _POSE, _TEXTURE, _SCALE, _DISTRACT, _OBLIQUE,
 _SHUTTER, _MARKERS) = range(1, 15)


def component_rng(seed: int, *keys: int) -> np.random.Generator:
    """The generator of one component: independent of every other component's draws."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), *map(int, keys)]))


@dataclass
class Reef:
    """The built reef. `mesh` is what mesh.ply holds (with truth arrays `labels`, `colony`); `render_mesh` is
    what the camera sees (the same object unless the config asks for coarse reconstruction)."""

    mesh: Mesh
    labels: np.ndarray
    colony: np.ndarray
    render_mesh: Mesh
    render_labels: np.ndarray
    render_colony: np.ndarray
    render_material: np.ndarray
    colonies: list
    terrains: list
    plot_bounds: list
    plot_of_face: np.ndarray = field(default=None)


def terrain_margin(cfg: SynthConfig) -> tuple[float, float]:
    """Substrate margin (x, y) in metres around a plot: what the outermost cameras see beyond it."""
    intr = gopro_intrinsics(cfg.image_size[0], cfg.image_size[1], cfg.focal_fraction, cfg.distortion)
    across, along = footprint(intr, cfg.altitude[1] + 0.3)
    across0, along0 = footprint(intr, float(np.mean(cfg.altitude)))
    tilt = (cfg.altitude[1] + 0.3) * np.tan(np.radians(abs(cfg.pitch_bias_deg) + 2.5 * cfg.tilt_deg))
    # outermost lines / shots sit 0.25 / 0.15 footprints inside the plot (survey_plan.lawnmower)
    return 0.5 * along - 0.15 * along0 + tilt + 0.15, 0.5 * across - 0.25 * across0 + tilt + 0.15


def build_reef(cfg: SynthConfig, seed: int) -> Reef:
    """Substrate and colonies of every plot, concatenated into one mesh (plots side by side along x)."""
    W, H = cfg.plot_size
    parts = {"render": MeshParts(), "mesh": MeshParts()}
    material = []
    all_colonies, terrains, bounds = [], [], []
    next_id = 0
    mx, my = terrain_margin(cfg)
    for p in range(cfg.n_plots):
        ox = p * (W + cfg.plot_gap)
        # the substrate extends past the colony plot so that no image sees past the edge of the world
        terrain = make_terrain(component_rng(seed, _TERRAIN, p), (W + 2 * mx, H + 2 * my), cfg.spacing, cfg.relief,
                               origin=(ox - mx, -my), inner=(ox, 0.0, ox + W, H), outer_stride=cfg.outer_stride)
        b = (ox, 0.0, ox + W, H)
        cols = colmod.place_colonies(component_rng(seed, _COLONIES, p), cfg.colonies_per_class, b, cfg.touch_prob,
                                     cfg.size_scale, first_id=next_id)
        next_id += len(cols)
        for key in parts:
            parts[key].add_substrate(terrain.vertices, terrain.faces)
        material.append(terrain.material)
        for c in cols:
            thin = colmod.build(c.params, cfg.spacing, coarse=False)
            geoms = {"render": thin}
            geoms["mesh"] = colmod.build(c.params, cfg.spacing, coarse=True) \
                if cfg.coarse and c.params["kind"] in ("fan", "rods", "plumes") else thin
            for key, g in geoms.items():
                parts[key].add(colmod.place_geometry(g, c, terrain), g.faces,
                               np.full(len(g.faces), c.class_id, np.int64), np.full(len(g.faces), c.id, np.int64))
            material.append(np.full(len(thin.faces), -1, np.int64))
        all_colonies.extend(cols)
        terrains.append(terrain)
        bounds.append(b)
    built = {k: p.build() for k, p in parts.items()}
    meshes = {k: b[0] for k, b in built.items()}
    lab = {k: b[1] for k, b in built.items()}
    col = {k: b[2] for k, b in built.items()}
    if not cfg.coarse:
        meshes["render"] = meshes["mesh"]
    return Reef(mesh=meshes["mesh"], labels=lab["mesh"], colony=col["mesh"], render_mesh=meshes["render"],
                render_labels=lab["render"], render_colony=col["render"], render_material=np.concatenate(material),
                colonies=all_colonies, terrains=terrains, plot_bounds=bounds)


def plan_survey(cfg: SynthConfig, seed: int, reef: Reef) -> tuple[list[Camera], dict[str, list[str]], list[int]]:
    """True cameras of every plot, the train/test split (per plot by camera-centre x: first
    `train_fraction` train) and the plot index of each camera."""
    intr = gopro_intrinsics(cfg.image_size[0], cfg.image_size[1], cfg.focal_fraction, cfg.distortion)
    cams, plot_of = [], []
    split = {"train": [], "test": []}
    for p, (terrain, b) in enumerate(zip(reef.terrains, reef.plot_bounds)):
        cs = lawnmower(component_rng(seed, _CAMERAS, p), b, terrain.height, intr, cfg.altitude, cfg.forward_overlap,
                       cfg.side_overlap, cfg.tilt_deg, cfg.pitch_bias_deg, label_prefix=f"P{p + 1}_")
        oblique = sfm_settings(cfg)["oblique_deg"]
        if oblique > 0:
            cs += oblique_strip(component_rng(seed, _OBLIQUE, p), b, terrain.height, intr, cfg.altitude,
                                cfg.forward_overlap, oblique, f"P{p + 1}_", len(cs) + 1)
        order = sorted(range(len(cs)), key=lambda i: (cs[i].center[0], cs[i].label))
        n_train = int(round(cfg.train_fraction * len(cs)))
        for rank, i in enumerate(order):
            split["train" if rank < n_train else "test"].append(cs[i].label + ".jpg")
        cams.extend(cs)
        plot_of.extend([p] * len(cs))
    split = {k: sorted(v) for k, v in split.items()}
    if cfg.rolling_shutter:
        cams = readout_motion(component_rng(seed, _SHUTTER), cams, cfg.readout_ms, cfg.swim_speed, cfg.turn_rate_deg)
    return cams, split, plot_of


def test_area(cfg: SynthConfig, plot_bounds: list) -> tuple[float, float, float, float]:
    """The held-out area (xmin, ymin, xmax, ymax) of an "area" split: the last plot, or its far half along x."""
    if cfg.test_area not in ("half", "plot"):
        raise ValueError(f"test_area must be 'half' or 'plot', not {cfg.test_area!r}")
    x0, y0, x1, y1 = plot_bounds[-1]
    if cfg.test_area == "half":
        x0 = 0.5 * (x0 + x1)
    return x0, y0, x1, y1


def area_split(cams: list[Camera], seen: list[np.ndarray], area: tuple[float, float, float, float]
               ) -> tuple[dict[str, list[str]], list[str]]:
    """A split held out by area: test = the images whose camera centre lies over `area`; their colonies
    (every colony with a pixel in a test image) are the test colonies; train = the images that show none
    of them. The rest (images outside the area that see a test colony) are left out of both.

    seen : per camera, (K,) int64 ids of the colonies with at least one pixel in its image.
    Returns ({"train": names, "test": names}, buffer names)."""
    x0, y0, x1, y1 = area
    is_test = [bool(x0 <= c.center[0] <= x1 and y0 <= c.center[1] <= y1) for c in cams]
    test_colonies = set()
    for t, s in zip(is_test, seen):
        if t:
            test_colonies.update(int(v) for v in s)
    split = {"train": [], "test": []}
    buffer = []
    for cam, t, s in zip(cams, is_test, seen):
        name = cam.label + ".jpg"
        if t:
            split["test"].append(name)
        elif test_colonies.isdisjoint(int(v) for v in s):
            split["train"].append(name)
        else:
            buffer.append(name)
    return {k: sorted(v) for k, v in split.items()}, sorted(buffer)


def distractors_record(patches: list[dict], boxes: list[dict], annotations: list[dict], n_images: int) -> dict:
    """truth/distractors.json: the look-alike patches (with the number of images showing each), their boxes
    per image, each class's median annotation box (w, h) in px (the false positives' typical size) and the
    number of images: what a simulated detector needs besides the annotations."""
    by_class: dict[int, list] = {}
    for a in annotations:
        by_class.setdefault(int(a["category_id"]), []).append(a["bbox"][2:])
    med = {str(c): [float(v) for v in np.median(np.array(wh, float), axis=0)] for c, wh in sorted(by_class.items())}
    views = np.bincount([b["patch_id"] for b in boxes], minlength=len(patches)) if boxes else np.zeros(len(patches), int)
    return {"patches": [{"id": p["id"], "center": p["center"], "radius": p["radius"], "n_faces": int(len(p["faces"])),
                         "n_views": int(views[p["id"]])} for p in patches],
            "boxes": boxes, "class_box_median": med, "n_images": n_images}


def write_true_motion(path: Path, cams: list[Camera]) -> None:
    """truth/true_rolling_shutter.json: each camera's readout motion (camera frame, the frame and units of
    truth/true_poses.json)."""
    _dump(path, {c.label: {"rotation": [float(v) for v in c.rolling_shutter.rotation.ravel()],
                           "translation": [float(v) for v in c.rolling_shutter.translation]} for c in cams},
          exact=True)


def _dump(path: Path, obj, indent: int | None = None, exact: bool = False) -> None:
    """Sorted-key JSON; floats rounded to 7 decimals unless `exact` (shortest round-trip repr)."""
    path.write_text(json.dumps(obj if exact else _rounded(obj), sort_keys=True, indent=indent) + "\n")


def _rounded(obj, nd: int = 7):
    if isinstance(obj, float):
        return round(obj, nd)
    if isinstance(obj, dict):
        return {k: _rounded(v, nd) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v, nd) for v in obj]
    if isinstance(obj, np.generic):
        return _rounded(obj.item(), nd)
    return obj


def _progress(iterable, total: int, enabled: bool, desc: str):
    if not enabled:
        return iterable
    try:
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, file=sys.stderr, leave=False)
    except ImportError:  # pragma: no cover
        return iterable


@dataclass
class Views:
    """What `render_views` gives: COCO images and annotations, per camera the ids (K,) of the colonies it
    shows, the look-alike patches and their boxes, the view counts (F,) of the render mesh's facets (None
    unless asked), the seconds spent rendering and the pixels rendered."""

    images: list
    annotations: list
    seen: list
    patches: list
    distractor_boxes: list
    counts: np.ndarray | None
    render_s: float
    pixels: int


def render_views(cfg: SynthConfig, seed: int, out: Path, reef: Reef, cams: list[Camera], class_of: dict,
                 caster: RayCaster, progress: bool, count_views: bool = False) -> Views:
    """Render every camera (images/ with cfg.images, else the instance map only, every cfg.label_step-th
    pixel) and box what it shows. count_views: also count, per facet, the renders that show it
    (sfm.view_counts of these renders)."""
    patches = place_distractors(component_rng(seed, _DISTRACT), reef.render_mesh.face_centroids, reef.render_colony,
                                reef.plot_bounds, cfg.distractor_density)
    renderer = None
    if cfg.images:
        app = face_appearance(component_rng(seed, _APPEAR), reef.render_mesh, reef.render_labels,
                              reef.render_colony, reef.render_material)
        renderer = Renderer(reef.render_mesh, app, component_rng(seed, _TEXTURE), cfg.sensor_noise, caster=caster)
    colony_lut = np.append(reef.render_colony, -1)
    dlut = patch_lut(reef.render_mesh.n_faces, patches)
    counter = sfmmod.ViewCounter(reef.render_mesh.n_faces) if count_views else None
    step = 1 if cfg.images else cfg.label_step
    distractor_boxes, images, annotations, seen = [], [], [], []
    render_s = 0.0
    pixels = 0
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = []
        for i, cam in enumerate(_progress(cams, len(cams), progress, f"synth {cfg.name}: rendering")):
            image_id = i + 1
            tr = time.perf_counter()
            name = cam.label + ".jpg"
            if renderer is not None:
                rgb, fids = renderer.render(cam, component_rng(seed, _RENDER, i))
                pending.append(pool.submit(lambda a, p: p.write_bytes(encode_jpeg(a, cfg.jpeg_quality)), rgb,
                                           out / "images" / name))
            else:  # the instance map only: the same rays as the renderer's
                fids = caster.render_face_ids(cam, step)
            render_s += time.perf_counter() - tr
            pixels += fids.size
            if counter is not None:
                counter.add(fids)
            images.append({"id": image_id, "file_name": name, "width": cam.width, "height": cam.height})
            inst = colony_lut[fids].ravel()
            seen.append(np.flatnonzero(np.bincount(inst[inst >= 0], minlength=1)))
            size = (cam.width, cam.height)
            for pid, (x0, y0, x1, y1), npx in instance_boxes(dlut[fids], cfg.min_box_pixels, cfg.min_box_side,
                                                             step, size):
                distractor_boxes.append({"image_id": image_id, "patch_id": int(pid), "bbox": [x0, y0, x1 - x0, y1 - y0],
                                         "area": npx})
            for cid, (x0, y0, x1, y1), npx in instance_boxes(colony_lut[fids], cfg.min_box_pixels, cfg.min_box_side,
                                                             step, size):
                annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": int(class_of[cid]),
                                    "bbox": [x0, y0, x1 - x0, y1 - y0], "area": npx, "iscrowd": 0,
                                    "colony_id": int(cid)})
        for f in pending:
            f.result()
    return Views(images, annotations, seen, patches, distractor_boxes, None if counter is None else counter.counts,
                 render_s, pixels)


def generate_survey(config: SynthConfig | str, seed: int, out: str | Path, progress: bool = True,
                    vocabulary: Vocabulary | None = None) -> dict:
    """Write a synthetic survey folder. Returns a summary dict (also in truth/synth.json["stats"])."""
    cfg = preset(config) if isinstance(config, str) else config
    vocab = vocabulary or Vocabulary.default()
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    timings = {}
    reef = build_reef(cfg, seed)
    timings["reef_s"] = time.perf_counter() - t0

    cams, split, plot_of = plan_survey(cfg, seed, reef)
    sfm = sfm_settings(cfg)
    class_of = {c.id: c.class_id for c in reef.colonies}

    # images and annotations (first: when the reconstruction's view counts need the same renders, one
    # render per camera serves both)
    t = time.perf_counter()
    caster = RayCaster(reef.render_mesh)
    share = sfm["hole_min_views"] > 0 and reef.mesh is reef.render_mesh and cfg.view_step == cfg.label_step \
        and (cfg.label_step == 1 or not cfg.images)
    views = render_views(cfg, seed, out, reef, cams, class_of, caster, progress, count_views=share)
    timings["render_s"] = views.render_s
    timings["images_s"] = time.perf_counter() - t

    # the reconstruction: holes and overhangs where the cameras saw little, a scale error per plot
    t = time.perf_counter()
    rec_mesh, kept, sfm_stats, scales = sfmmod.reconstruct(
        reef.mesh, reef.colony, cams, cfg.n_plots, component_rng(seed, _SCALE), sfm["hole_min_views"],
        cfg.overhang_fill, sfm["scale_error"], cfg.view_step, counts=views.counts,
        caster=caster if reef.mesh is reef.render_mesh else None)
    if sfm["scale_error"] > 0:
        rec_mesh = Mesh(sfmmod.plot_scale(rec_mesh.vertices, reef.plot_bounds, scales), rec_mesh.faces)
    timings["sfm_s"] = time.perf_counter() - t

    # facet labels the pipeline gets
    t = time.perf_counter()
    plot_area = cfg.plot_size[0] * cfg.plot_size[1] * cfg.n_plots
    rec_labels, rec_colony = reef.labels[kept], reef.colony[kept]
    pred, lstats = noisy_labels(component_rng(seed, _LABELS), rec_mesh.face_centroids, rec_labels, rec_colony,
                                cfg.label_accuracy, cfg.bleed, cfg.substrate_fp_patches, plot_area)
    save_mesh(out / "mesh.ply", Mesh(rec_mesh.vertices, rec_mesh.faces, face_labels=pred))
    np.save(out / "truth" / "face_labels.npy", rec_labels.astype(np.int64))
    np.save(out / "truth" / "face_colony.npy", rec_colony.astype(np.int64))
    names = {i: vocab.name(i) for i in vocab.ids}
    records = colony_records(reef.mesh, reef.colony, class_of, names)
    touching = {c.id: c.touching for c in reef.colonies}
    for r in records:
        r["touching"] = int(touching.get(r["id"], -1))
        r["plot"] = int(next(p for p, b in enumerate(reef.plot_bounds) if b[0] <= r["obb"]["center"][0] <= b[2] + 1e-9)
                        if reef.plot_bounds else 0)
    _dump(out / "truth" / "colonies.json", records, indent=1)
    timings["labels_truth_s"] = time.perf_counter() - t

    # cameras: SfM pose error, and the plot's scale error on the centres
    xml_cams = perturb_poses(component_rng(seed, _POSE), cams, sfm["pose_noise_deg"], sfm["pose_noise_m"])
    if sfm["scale_error"] > 0:
        scaled = []
        for cam in xml_cams:
            pose = cam.pose.copy()
            pose[:3, 3] = sfmmod.plot_scale(pose[:3, 3][None], reef.plot_bounds, scales)[0]
            scaled.append(sfmmod.scale_motion(cam.with_pose(pose), reef.plot_bounds, scales))
        xml_cams = scaled
    T = chunk_transform(component_rng(seed, _CHUNK))
    written = xml_cams
    if cfg.markers > 0:  # coded targets: drawn here, at generation 0; evolve reads them from truth/markers.json
        world = place_targets(component_rng(seed, _MARKERS), reef.mesh, reef.colony, reef.plot_bounds, cfg.markers)
        # where the reconstruction has them, as the mesh and the camera centres above (unscaled without a
        # scale error: exactly the world, so `--sfm ideal` projections are those of the true cameras)
        survey = sfmmod.plot_scale(world, reef.plot_bounds, scales) if sfm["scale_error"] > 0 else world
        written, record = with_targets(component_rng(seed, _MARKERS, 1), xml_cams, cams, reef.render_mesh, world,
                                       survey, cfg.marker_noise_px)
        _dump(out / "truth" / "markers.json", record, indent=1, exact=True)
    write_metashape_xml(out / "cameras.xml", written, chunk_transform=T, version="1.4.0")
    _dump(out / "truth" / "true_poses.json", {c.label: [float(v) for v in c.pose.ravel()] for c in cams}, exact=True)
    if cfg.rolling_shutter:
        write_true_motion(out / "truth" / "true_rolling_shutter.json", cams)

    images, annotations, seen = views.images, views.annotations, views.seen
    patches, distractor_boxes = views.patches, views.distractor_boxes
    buffer: list[str] = []
    if cfg.split == "area":
        split, buffer = area_split(cams, seen, test_area(cfg, reef.plot_bounds))
        if not split["train"] or not split["test"]:
            raise ValueError(f"the area split of preset {cfg.name!r} leaves {len(split['train'])} train and "
                             f"{len(split['test'])} test images: use split='portions' for so small a survey")
    elif cfg.split != "portions":
        raise ValueError(f"split must be 'area' or 'portions', not {cfg.split!r}")
    _dump(out / "split.json", split, indent=1)
    coco = {"info": {"description": f"reeflift synthetic survey, preset {cfg.name}, seed {seed}"},
            "images": images, "categories": vocab.coco_categories(), "annotations": annotations}
    _dump(out / "annotations.json", coco)
    _dump(out / "truth" / "distractors.json", distractors_record(patches, distractor_boxes, annotations, len(images)))
    timings["total_s"] = time.perf_counter() - t0

    n_classes_present = sorted({c.class_id for c in reef.colonies})
    stats = {
        "n_faces": int(rec_mesh.n_faces), "n_vertices": int(rec_mesh.n_vertices), "n_true_faces": int(reef.mesh.n_faces),
        "n_render_faces": int(reef.render_mesh.n_faces), "n_colonies": len(reef.colonies),
        "colonies_per_class": {vocab.name(c): sum(1 for q in reef.colonies if q.class_id == c) for c in vocab.ids},
        "n_touching": sum(1 for c in reef.colonies if c.touching >= 0),
        "n_images": len(cams), "n_train": len(split["train"]), "n_test": len(split["test"]),
        "split": cfg.split, "n_buffer": len(buffer), "buffer_images": buffer,
        "n_annotations": len(annotations), "classes_present": n_classes_present,
        "labels": lstats, "sfm": {"mode": cfg.sfm, **sfm, **sfm_stats}, "n_distractors": len(patches),
        "n_distractor_boxes": len(distractor_boxes),
    }
    meta = {"seed": int(seed), "config": cfg.to_dict(), "stats": _rounded(stats), "chunk_transform": T.tolist(),
            "plot_bounds": [list(b) for b in reef.plot_bounds]}
    # timings differ between runs: they are returned, not written (the folder must be byte-identical)
    _dump(out / "truth" / "synth.json", meta, indent=1, exact=True)
    stats_out = dict(stats)
    timings["render_mpx_per_s"] = views.pixels / max(views.render_s, 1e-9) / 1e6
    timings["pixels"] = views.pixels
    stats_out["timings"] = timings
    return stats_out
