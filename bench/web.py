"""How fast the web page's 3D view opens on a large survey mesh (issue goal: a 914K-facet survey interactive within
5 s, served from the cache after the first time).

Builds a rugose labelled grid mesh of about --faces facets (the `standard` preset has 914,375), uploads it to a
real API (SQLite, a temporary folder), and opens the survey's 3D page in Debian's chromium (Playwright) twice: cold
(the decimated copy is built) and warm (served from the cache). Reports each opening from navigation to the first
frame drawn, the server's build time, the bytes sent, and, as the reference measured in the same run, raw Open3D
quadric decimation of the same mesh.

    .venv/bin/python bench/web.py [--faces 914375] [--target 200000]
"""
from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def grid_mesh(n_faces: int, seed: int = 0):
    from core.mesh import Mesh

    n = int(np.ceil(np.sqrt(n_faces / 2))) + 1
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, 20, n), np.linspace(0, 20, n), indexing="ij")
    z = 0.3 * np.sin(x * 1.7) * np.cos(y * 1.3) + 0.02 * rng.standard_normal(x.shape)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = np.arange((n - 1) * (n - 1))
    r, c = i // (n - 1), i % (n - 1)
    a, b, d, e = r * n + c, (r + 1) * n + c, r * n + c + 1, (r + 1) * n + c + 1
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([d, b, e], 1)])[:n_faces]
    cent = v[faces].mean(axis=1)
    labels = np.zeros(len(faces), dtype=np.int64)
    for k in range(60):  # round colonies of the seven classes
        cx, cy, rad = rng.uniform(1, 19), rng.uniform(1, 19), rng.uniform(0.2, 0.8)
        labels[np.hypot(cent[:, 0] - cx, cent[:, 1] - cy) < rad] = 1 + k % 7
    return Mesh(v, faces, labels)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=914_375)
    ap.add_argument("--target", type=int, default=200_000)
    args = ap.parse_args()

    import open3d as o3d

    if not (ROOT / "services" / "web" / "node_modules" / "three").is_dir():
        print("three.js is not installed in services/web/node_modules (make install): the page cannot draw", file=sys.stderr)
        return 2

    from core.io.mesh import save_mesh
    from services.client import Client

    tmp = Path(tempfile.mkdtemp(prefix="reeflift-bench-web-"))
    try:
        print(f"load average at start: {open('/proc/loadavg').read().split()[0]}")
        mesh = grid_mesh(args.faces)
        save_mesh(tmp / "mesh.ply", mesh)
        print(f"mesh: {mesh.n_faces:,} facets, {(tmp / 'mesh.ply').stat().st_size / 1e6:.1f} MB PLY")
        t = time.perf_counter()
        src = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices - mesh.vertices.mean(0)),
                                        o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
        src.simplify_quadric_decimation(target_number_of_triangles=args.target)
        raw = time.perf_counter() - t
        print(f"reference: raw Open3D quadric decimation to {args.target:,} facets: {raw:.2f} s")

        db = f"sqlite:///{tmp}/api.db"
        env = dict(os.environ, REEFLIFT_DATABASE_URL=db, REEFLIFT_STORAGE_DIR=str(tmp / "store"), PYTHONPATH=str(ROOT))
        from services.store.db import make_engine, make_session_factory, run_migrations
        from services.store.keys import create_key

        run_migrations(db)
        with make_session_factory(make_engine(db))() as s:
            key, _ = create_key(s, "bench", "write")
            s.commit()
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        url = f"http://127.0.0.1:{port}"
        api = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "services.api.app:create_app",
                                "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=env)
        try:
            c = Client(url, key, timeout=600)
            for _ in range(300):
                try:
                    c.health()
                    break
                except Exception:  # noqa: BLE001 - not up yet
                    time.sleep(0.1)
            site = c.create_site("bench")
            sv = c.create_survey(site["id"], "big", "2024-05-01")
            c.upload_mesh(sv["id"], tmp / "mesh.ply")
            from playwright.sync_api import sync_playwright

            with sync_playwright() as p:
                b = p.chromium.launch(executable_path=shutil.which("chromium"), args=[
                    "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
                page = b.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url + "/")
                page.evaluate("k => sessionStorage.setItem('reeflift.key', k)", key)
                for label in ("cold (decimated copy built)", "warm (from the cache)"):
                    page.goto(url + "/#/")
                    page.get_by_role("heading", name="Sites").wait_for()
                    t = time.perf_counter()
                    page.goto(f"{url}/#/surveys/{sv['id']}/3d")
                    page.wait_for_selector("#viewer[data-ready='1']", timeout=600_000)
                    wall = time.perf_counter() - t
                    faces = page.get_attribute("#viewer", "data-faces")
                    print(f"3D view {label}: interactive {wall:.2f} s after navigation, {int(faces):,} facets drawn")
                b.close()
            print(f"load average at end: {open('/proc/loadavg').read().split()[0]}")
            cache = list((tmp / "store" / "cache").glob("view-*.bin"))
            print(f"cached view mesh: {cache[0].stat().st_size / 1e6:.1f} MB" if cache else "no cache file")
        finally:
            api.terminate()
            api.wait(timeout=30)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
