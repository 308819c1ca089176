"""Time each lifting stage on a survey (goal on `standard`, 2 cores: base 2 s, consensus incl. measurements 10 s).

usage: .venv/bin/python bench/lift.py SURVEY [--detections FILE] [--json OUT]
Without --detections the survey's annotations are used as oracle detections (score 1).
Reference, in the same run: raw Open3D building this mesh's scene and casting as many rays as consensus cast (in
as many calls): the raycasting floor of the stage times.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("survey")
    ap.add_argument("--detections")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    from core.io.coco import read_coco_results
    from core.lifting.lift import lift_base, survey_cameras
    from core.lifting.measure import estimate_up, measure_colonies
    from core.lifting.merge import merge_boxes
    from core.pipeline import run_pipeline
    from core.survey import load_survey

    t = {}
    t0 = time.perf_counter()
    s = load_survey(args.survey)
    t["load_survey"] = time.perf_counter() - t0
    dets = read_coco_results(args.detections, s.annotations) if args.detections else s.annotations.boxes_for()
    t0 = time.perf_counter()
    s.caster.cast([[0, 0, 0]], [[0, 0, 1]])  # build the BVH outside the timings
    t["bvh"] = time.perf_counter() - t0
    cams = survey_cameras(s)
    t0 = time.perf_counter(); base = lift_base(s.caster, cams, dets); t["base_lift"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    merge_boxes(base.boxes[base.valid], dets.class_ids[base.valid], 0.6,
                scale=float(((s.mesh.bounds[1] - s.mesh.bounds[0]) ** 2).sum() ** 0.5))
    t["base_merge"] = time.perf_counter() - t0
    t0 = time.perf_counter(); cols = run_pipeline(s, dets, "base", 0.6, measure=False); t["base_total"] = time.perf_counter() - t0
    t0 = time.perf_counter(); cols = run_pipeline(s, dets, "refine2", 0.6, measure=False); t["refine2_total"] = time.perf_counter() - t0
    stages = {}
    last = [time.perf_counter(), "start"]

    def prog(f, stage):
        now = time.perf_counter()
        stages[last[1]] = stages.get(last[1], 0.0) + now - last[0]
        last[0], last[1] = now, stage

    cast_calls = [0, 0]  # every ray consensus casts (RayCaster.visible casts through `cast` too)
    inner_cast = s.caster.cast

    def counting_cast(origins, directions, *a, **k):
        cast_calls[0] += 1
        cast_calls[1] += len(np.asarray(directions).reshape(-1, 3))
        return inner_cast(origins, directions, *a, **k)

    s.caster.cast = counting_cast
    t0 = time.perf_counter(); cols = run_pipeline(s, dets, "consensus", measure=True, progress=prog)
    t["consensus_total_with_measure"] = time.perf_counter() - t0
    s.caster.cast = inner_cast
    for k, v in stages.items():
        t[f"consensus:{k}"] = v
    t0 = time.perf_counter()
    measure_colonies(s.mesh, cols, estimate_up(s.cameras.values(), camera_set_up=s.cameras.up))
    t["measure_only"] = time.perf_counter() - t0
    reference = raw_open3d_reference(s.mesh, cast_calls[1], cast_calls[0])
    info = {"survey": args.survey, "n_images": len(s.images), "n_detections": len(dets), "n_faces": s.mesh.n_faces,
            "n_colonies_consensus": len(cols), "seconds": {k: round(v, 3) for k, v in t.items()},
            "consensus_rays": cast_calls[1], "consensus_cast_calls": cast_calls[0], "reference": reference}
    print(json.dumps(info, indent=1))
    print(f"consensus with measurements {t['consensus_total_with_measure']:.2f} s cast {cast_calls[1]:,} rays in "
          f"{cast_calls[0]:,} calls; reference, raw Open3D in the same run: the scene of this mesh built in "
          f"{reference['build_s']:.2f} s, {cast_calls[1]:,} rays cast in {reference['cast_s']:.2f} s "
          f"(one call per {reference['rays_per_call']:,} rays, as consensus's calls average)")
    if args.json:
        Path(args.json).write_text(json.dumps(info, indent=1))
    return 0


def raw_open3d_reference(mesh, n_rays: int, n_calls: int, seed: int = 0) -> dict:
    """Raw Open3D on the same mesh: RaycastingScene build, and `n_rays` rays toward random facets from above (in
    `n_calls` calls of equal size): the floor of the raycasting consensus does, measured in the same run."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    origin = mesh.vertices.mean(axis=0)
    t0 = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((mesh.vertices - origin).astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32)))  # the BVH is built on the first cast
    build = time.perf_counter() - t0
    target = mesh.face_centroids[rng.integers(0, mesh.n_faces, max(n_rays, 1))] - origin
    start = target + np.array([0.0, 0.0, 2.0]) + rng.normal(0, 0.5, target.shape)
    rays = np.hstack([start, target - start]).astype(np.float32)
    per = max(1, -(-len(rays) // max(n_calls, 1)))
    t0 = time.perf_counter()
    for a in range(0, len(rays), per):
        scene.cast_rays(o3d.core.Tensor(rays[a:a + per]))
    return {"build_s": round(build, 3), "cast_s": round(time.perf_counter() - t0, 3), "rays": int(n_rays),
            "rays_per_call": int(per)}


if __name__ == "__main__":
    raise SystemExit(main())
