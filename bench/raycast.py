"""Rays per second of RayCaster.cast next to raw Open3D cast_rays, measured in the same run; then the
cost of `Camera.project` with a rolling shutter next to the same camera's global shutter (same points,
interleaved; best and median of N, wall and CPU time; goal: at most 3x).

    .venv/bin/python bench/raycast.py [--faces 300000] [--rays 2000000] [--repeat 5] [--points 1000000]

The mesh is a rugose plot at UTM-like coordinates; rays are a downward-looking camera's pixel rays.
Raw Open3D gets a ready float32 (N, 6) tensor (its best case); RayCaster.cast takes float64 world rays
and returns face ids and float64 distances (hit points are computed lazily).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.cameras import Camera, Distortion, Intrinsics, RollingShutter, look_at  # noqa: E402
from core.mesh import Mesh  # noqa: E402
from core.raycast import RayCaster  # noqa: E402


def rugose_plot(n_faces: int, offset=(5e5, 8e6, 0.0)) -> Mesh:
    n = int(np.sqrt(n_faces / 2)) + 1
    xs, ys = np.meshgrid(np.linspace(0, 15, n), np.linspace(0, 15, n))
    z = 0.3 * np.sin(xs * 1.3) * np.cos(ys * 0.9) + 0.05 * np.sin(xs * 9) * np.sin(ys * 7)
    v = np.stack([xs.ravel(), ys.ravel(), z.ravel()], 1) + np.asarray(offset)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return Mesh(v, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=300_000)
    ap.add_argument("--rays", type=int, default=2_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--points", type=int, default=1_000_000)
    args = ap.parse_args()
    mesh = rugose_plot(args.faces)
    rng = np.random.default_rng(0)
    centre = mesh.vertices.mean(axis=0)
    origins = centre + np.array([0.0, 0.0, 2.0]) + rng.uniform(-5, 5, (args.rays, 3)) * [1, 1, 0]
    dirs = np.column_stack([rng.normal(0, 0.4, args.rays), rng.normal(0, 0.3, args.rays), -np.ones(args.rays)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)

    caster = RayCaster(mesh)
    caster.cast(origins[:1000], dirs[:1000])  # build the BVH outside the timing
    raw_scene = o3d.t.geometry.RaycastingScene()
    raw_scene.add_triangles(o3d.core.Tensor((mesh.vertices - caster.origin).astype(np.float32)),
                            o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    raw_rays = o3d.core.Tensor(np.hstack([origins - caster.origin, dirs]).astype(np.float32))
    raw_scene.cast_rays(raw_rays[:1000])

    # Interleaved, wall and CPU time; best and median of N (on a loaded machine the median is the figure).
    raw_t, ours_t, raw_cpu, ours_cpu = [], [], [], []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        ans = raw_scene.cast_rays(raw_rays)
        ans["t_hit"].numpy(), ans["primitive_ids"].numpy()
        raw_t.append(time.perf_counter() - t0)
        raw_cpu.append(time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        hits = caster.cast(origins, dirs)
        ours_t.append(time.perf_counter() - t0)
        ours_cpu.append(time.process_time() - c0)
    print(f"mesh: {mesh.n_faces} faces at offset (5e5, 8e6, 0); rays: {args.rays}; hit fraction {hits.hit.mean():.3f}")
    for name, t in (("raw Open3D cast_rays", raw_t), ("RayCaster.cast      ", ours_t)):
        print(f"{name} : {args.rays / min(t) / 1e6:6.2f} M rays/s best, {args.rays / np.median(t) / 1e6:6.2f} median "
              f"of {args.repeat}")
    print(f"ratio                : {100 * min(raw_t) / min(ours_t):5.1f} % of raw best, "
          f"{100 * np.median(raw_t) / np.median(ours_t):5.1f} % median, CPU time "
          f"{100 * np.median(raw_cpu) / np.median(ours_cpu):5.1f} % median (goal >= 90 %)")
    rolling_shutter_row(args.points, args.repeat)


def rolling_shutter_row(n_points: int, repeat: int) -> None:
    """Camera.project of the same points through a global- and a rolling-shutter camera."""
    intr = Intrinsics(4000, 3000, 2900.0, 2905.0, 2011.5, 1493.0, 0.4,
                      Distortion(k1=-0.12, k2=0.03, k3=-0.004, p1=0.0006, p2=-0.0004))
    pose = look_at(np.array([0.0, 0.0, 10.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    # A drone-like readout: ~1.5 degrees of turn and 5 cm of travel from the middle to the last row.
    axis = np.array([0.012, -0.02, 0.008])
    angle = np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]) / angle
    rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    glob = Camera("g", intr, pose)
    rolling = Camera("r", intr, pose, rolling_shutter=RollingShutter(rot, np.array([0.03, -0.04, 0.005])))
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-6, 6, n_points), rng.uniform(-4.5, 4.5, n_points),
                           rng.uniform(-1, 1, n_points)])
    glob.project(pts[:1000]), rolling.project(pts[:1000])
    # CPU time as well as wall time: on a shared machine the wall clock also counts waiting for a core.
    g_t, r_t, g_cpu, r_cpu = [], [], [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        glob.project(pts)
        g_t.append(time.perf_counter() - t0)
        g_cpu.append(time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        px = rolling.project(pts)
        r_t.append(time.perf_counter() - t0)
        r_cpu.append(time.process_time() - c0)
    inside = np.isfinite(px[:, 0]).mean()
    print(f"project, {n_points} points ({100 * inside:.0f} % in front and in view), best / median of {repeat}, "
          "wall / CPU:")
    print(f"  global shutter     : {min(g_t) * 1e3:8.1f} / {min(g_cpu) * 1e3:8.1f} ms best, "
          f"{np.median(g_t) * 1e3:8.1f} / {np.median(g_cpu) * 1e3:8.1f} ms median")
    print(f"  rolling shutter    : {min(r_t) * 1e3:8.1f} / {min(r_cpu) * 1e3:8.1f} ms best, "
          f"{np.median(r_t) * 1e3:8.1f} / {np.median(r_cpu) * 1e3:8.1f} ms median")
    print(f"  ratio              : {min(r_t) / min(g_t):.2f}x / {min(r_cpu) / min(g_cpu):.2f}x best, "
          f"{np.median(r_t) / np.median(g_t):.2f}x / {np.median(r_cpu) / np.median(g_cpu):.2f}x median (goal <= 3x)")

if __name__ == "__main__":
    main()
