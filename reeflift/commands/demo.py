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
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import json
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
        # the demo's own service stops when it ends; the last lines say how to serve its state again
        _say(f"while the demo runs, its web page is at {url}/ (sign in with the API key {key})")
        site = client.create_site("Demo reef", region="synthetic")
        survey = client.create_survey(site["id"], f"{args.preset} survey", "2024-05-01", notes="reeflift demo")
        _say(f"uploading {survey_dir.name} to survey {survey['id']} over HTTP ...")
        client.upload_survey(survey["id"], survey_dir, detections={PROFILE: dets}, log=lambda s: _say(f"  {s}"))
        params = {"detections": PROFILE, "method": args.method}
        if args.method != "consensus":  # consensus groups views by its own rules, with no merge threshold
            params["tau_merge"] = args.tau_merge
        job = client.submit_job(survey["id"], "pipeline", params)
        _say(f"pipeline job {job['id']}: {params}")
        job = wait_with_bar(client, job["id"], poll=0.3, stream=sys.stdout)
        if job["state"] != "succeeded":
            _say(f"job {job['state']}: {job.get('error')}")
            print(job.get("log", "")[-3000:])
            return 1
        inv = client.inventory(site["id"], job_id=job["id"])
        _print_inventory(inv, _true_count(survey_dir))
        try:
            _print_report(client.report(job["id"]))
        except Exception as exc:  # noqa: BLE001
            _say(f"no evaluation report: {exc}")
        print()
        _say(f"done: job {job['id']} finished at {job['finished_at']}.")
        _say(f"to see it on the web page: `reeflift serve --var {service}`, then open http://127.0.0.1:8000/ "
             f"and sign in with the API key {key}")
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


def _true_count(survey_dir: Path) -> int | None:
    """How many colonies the synthetic survey really has (its truth), None when it does not say."""
    try:
        return int(json.loads((survey_dir / "truth" / "synth.json").read_text())["stats"]["n_colonies"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _print_inventory(inv: dict, n_true: int | None) -> None:
    from reeflift.commands.client import format_inventory

    print("\nColony inventory: the colonies the job found in the whole survey (every image's detections)")
    print("  " + format_inventory(inv).replace("\n", "\n  "))
    if n_true is not None:
        print(f"  (the synthetic survey really has {n_true} colonies: its truth, which a real survey lacks)")


def _scope_of_row(row: dict) -> str:
    """Which colonies a report row scores and on which images, in words."""
    n_eval = row.get("n_eval_images")
    scored = f"scored on the {n_eval} test images" if row.get("split") == "test" else f"scored on {n_eval} images"
    if str(row.get("lift_scope", "")).startswith("none"):
        return f"reference: the true colonies themselves, {scored}"
    if row.get("lift_scope") == "all":
        return (f"whole survey: all {row.get('n_lifted_images')} images' detections lifted (the inventory's "
                f"colonies), {scored}")
    return f"test split: only the {row.get('n_lifted_images')} test images' detections lifted, {scored}"


def _print_report(rep: dict) -> None:
    rows = (rep.get("report") or {}).get("rows", [])
    print("\nEvaluation against the synthetic truth (thesis protocol: 3D boxes projected into the test images, "
          "11-point AP at IoU 0.25; AP in %)")
    for row in rows:
        method = row.get("method")
        # consensus has no merge threshold: the job's tau_merge is only used by base/refine1/refine2
        tau = "" if row.get("tau_merge") is None else f", tau_merge {row['tau_merge']}"
        print(f"\n  {_scope_of_row(row)}")
        print(f"  detections {row.get('detections')}, method {method}{tau}")
        if row.get("map_2d") is not None:
            print(f"    mAP 2D (the detections themselves, IoU 0.5): {row['map_2d']:.1f}")
        print(f"    mAP 3D (colonies projected into the test images): {row.get('map_3d'):.1f}, "
              f"occlusion-aware {row.get('map_3d_occl'):.1f}")
        if row.get("ap3d_iou25") is not None:
            print(f"    true 3D AP at IoU 0.25: {row['ap3d_iou25']:.1f}, at IoU 0.5: {row.get('ap3d_iou50'):.1f}; "
                  f"{row.get('n_pred')} colonies found of the {row.get('n_true')} true ones seen in the test images")


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="generate a synthetic survey, run it through the service, show colonies")
    p.add_argument("--var", default="./var/demo")
    p.add_argument("--preset", default="tiny", choices=["tiny", "small", "standard"],
                   help="synthetic survey size (tiny: ~15 s to generate; small takes minutes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--method", default="consensus", choices=["base", "refine1", "refine2", "consensus"])
    p.add_argument("--tau-merge", type=float, default=0.6, help="merge threshold of base/refine1/refine2 "
                   "(consensus does not use one)")
    p.add_argument("--port", type=int, default=0, help="default: a free port")
    p.add_argument("--keep", action="store_true", help="keep the service state of earlier demo runs")
    p.set_defaults(func=_demo)
