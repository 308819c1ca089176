"""`reeflift demo`: the whole service on a synthetic survey, on a fresh clone, with nothing to install.

1. generates a `tiny` synthetic survey under ./var/demo/survey (cached; `small` takes minutes here),
   and simulated detections of the `thesis-faster-rcnn` profile;
2. starts `reeflift serve` (SQLite + file broker under ./var/demo/service) on a free port with an API
   key it creates;
3. uploads the survey over HTTP (services.client), submits a pipeline job on the detection set, shows
   its progress until it finishes, prints the colony inventory and the AP summary;
4. stops the service.
"""
from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

PROFILE = "thesis-faster-rcnn"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _say(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


def _generate(var: Path, preset: str, seed: int) -> tuple[Path, Path]:
    survey = var / f"survey-{preset}-{seed}"
    dets = var / f"detections-{PROFILE}-{preset}-{seed}.json"
    py = [sys.executable, "-m", "reeflift"]
    if not (survey / "annotations.json").exists():
        _say(f"generating a synthetic '{preset}' survey (seed {seed}) in {survey} ...")
        tmp = survey.with_name(survey.name + ".partial")
        subprocess.run(py + ["synth", "--preset", preset, "--seed", str(seed), "--out", str(tmp), "--quiet"],
                       check=True)
        if survey.exists():
            import shutil

            shutil.rmtree(survey)
        os.replace(tmp, survey)
    else:
        _say(f"reusing the synthetic survey in {survey}")
    if not dets.exists():
        _say(f"simulating '{PROFILE}' detections ...")
        subprocess.run(py + ["synth", "detections", str(survey), "--profile", PROFILE, "--seed", str(seed),
                             "--out", str(dets)], check=True)
    return survey, dets


def _demo(args: argparse.Namespace) -> int:
    from reeflift.commands.client import wait_with_bar
    from reeflift.commands.serve import embedded_env
    from services.client import Client

    var = Path(args.var).resolve()
    var.mkdir(parents=True, exist_ok=True)
    survey_dir, dets = _generate(var, args.preset, args.seed)

    service = var / "service"
    if service.exists() and not args.keep:
        import shutil

        shutil.rmtree(service)  # a fresh service state per demo run
    service.mkdir(parents=True, exist_ok=True)
    env = embedded_env(service, base={k: v for k, v in os.environ.items() if not k.startswith("REEFLIFT_")})
    from services.store.db import make_engine, make_session_factory, run_migrations
    from services.store.keys import create_key

    run_migrations(env["REEFLIFT_DATABASE_URL"])
    engine = make_engine(env["REEFLIFT_DATABASE_URL"])
    with make_session_factory(engine)() as s:
        key, _ = create_key(s, "demo lab", "write", name="reeflift demo")
        s.commit()
    engine.dispose()

    port = args.port or _free_port()
    url = f"http://127.0.0.1:{port}"
    _say(f"starting the service on {url} (log: {service / 'serve.log'})")
    serve = subprocess.Popen([sys.executable, "-m", "reeflift", "serve", "--port", str(port), "--var", str(service),
                              "--quiet", "--concurrency", "2"], env=env, start_new_session=True)
    client = Client(url, key)
    try:
        for _ in range(600):
            try:
                client.health()
                break
            except Exception:  # noqa: BLE001 - not up yet
                if serve.poll() is not None:
                    _say("the service did not start; see " + str(service / "serve.log"))
                    return 1
                time.sleep(0.1)
        _say(f"the web page: {url}/  (sign in with the API key {key})")
        site = client.create_site("Demo reef", region="synthetic")
        survey = client.create_survey(site["id"], f"{args.preset} survey", "2024-05-01", notes="reeflift demo")
        _say(f"uploading {survey_dir.name} to survey {survey['id']} over HTTP ...")
        client.upload_survey(survey["id"], survey_dir, detections={PROFILE: dets}, log=lambda s: _say(f"  {s}"))
        params = {"detections": PROFILE, "method": args.method, "tau_merge": args.tau_merge}
        job = client.submit_job(survey["id"], "pipeline", params)
        _say(f"pipeline job {job['id']}: {params}")
        job = wait_with_bar(client, job["id"], poll=0.3, stream=sys.stdout)
        if job["state"] != "succeeded":
            _say(f"job {job['state']}: {job.get('error')}")
            print(job.get("log", "")[-3000:])
            return 1
        inv = client.inventory(site["id"], job_id=job["id"])
        _print_inventory(inv)
        try:
            _print_report(client.report(job["id"]))
        except Exception as exc:  # noqa: BLE001
            _say(f"no evaluation report: {exc}")
        _say(f"done: job {job['id']} finished at {job['finished_at']}; service state kept in {service} "
             f"(`reeflift serve --var {service}` serves it again, the web page at http://127.0.0.1:8000/; "
             f"sign in with the API key {key})")
        return 0
    finally:
        client.close()
        if serve.poll() is None:
            os.killpg(serve.pid, signal.SIGTERM)
            try:
                serve.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(serve.pid, signal.SIGKILL)
                serve.wait()
        _say("service stopped")


def _print_inventory(inv: dict) -> None:
    print("\nColony inventory")
    for sv in inv.get("surveys", []):
        # areas in m2 only when the survey's scale is known; never call model units metres
        area = "m2" if sv.get("units", inv.get("units")) == "m" else "model units^2"
        print(f"  survey {sv.get('survey_id')} '{sv.get('name')}' ({sv.get('date')}): {sv.get('count')} colonies, "
              f"planar {sv.get('planar_area', 0):.3f} {area}, surface {sv.get('surface_area', 0):.3f} {area}")
        rows = sv.get("classes", [])
        print(f"    {'class':<22} {'count':>6} {'planar ' + area:>18} {'surface ' + area:>19}")
        for r in rows:
            print(f"    {r.get('class_name', '?')[:22]:<22} {r.get('count', 0):>6} {r.get('planar_area', 0):>18.3f} "
                  f"{r.get('surface_area', 0):>19.3f}")
    if not inv.get("surveys"):
        print("  ", inv)


def _print_report(rep: dict) -> None:
    rows = rep.get("report", {}).get("rows", [])
    print("\nEvaluation (thesis protocol: 3D boxes projected into the test images, 11-point AP, IoU 0.25)")
    for row in rows:
        print(f"  detections {row.get('detections')}, method {row.get('method')}, tau_merge {row.get('tau_merge')}")
        print(f"  mAP 2D (detections, IoU 0.5): {row.get('map_2d')}")
        print(f"  mAP 3D (projected colonies):  {row.get('map_3d')}   occlusion-aware: {row.get('map_3d_occl')}")
        if row.get("ap3d_iou25") is not None:
            print(f"  true 3D AP@0.25: {row.get('ap3d_iou25')}  AP@0.5: {row.get('ap3d_iou50')}  "
                  f"colonies {row.get('n_pred')} found / {row.get('n_true')} true")
        for name, ap in (row.get("ap_3d") or {}).items():
            print(f"    AP3D {name:<22} {ap}")


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="generate a synthetic survey, run it through the service, show colonies")
    p.add_argument("--var", default="./var/demo")
    p.add_argument("--preset", default="tiny", choices=["tiny", "small", "standard"],
                   help="synthetic survey size (tiny: ~15 s to generate; small takes minutes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--method", default="consensus", choices=["base", "refine1", "refine2", "consensus"])
    p.add_argument("--tau-merge", type=float, default=0.6)
    p.add_argument("--port", type=int, default=0, help="default: a free port")
    p.add_argument("--keep", action="store_true", help="keep the service state of earlier demo runs")
    p.set_defaults(func=_demo)
