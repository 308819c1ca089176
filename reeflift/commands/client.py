"""`reeflift client ...`: the HTTP API from the command line (services/client.py).

    reeflift client --url URL --key KEY sites create NAME [--region R]      (or REEFLIFT_URL / REEFLIFT_API_KEY)
    reeflift client sites list
    reeflift client surveys create SITE_ID NAME DATE [--metres-per-unit S] | surveys list [--site-id ID]
    reeflift client surveys summary SURVEY_ID | surveys scale SURVEY_ID (S | unknown)
    reeflift client upload SURVEY_ID [--mesh F --labels F --cameras F|DIR --images DIR|ARCHIVE --annotations F
                                      --detections NAME=FILE ... --truth DIR --split FILE]
    reeflift client jobs submit SURVEY_ID --kind K [--params JSON] [--wait]
    reeflift client jobs wait JOB_ID | jobs get JOB_ID | jobs list | jobs cancel JOB_ID | jobs retry JOB_ID
    reeflift client colonies list --survey-id ID [--class-name N] [--job-id J] [--limit N]
    reeflift client surveys current SURVEY_ID [--job-id J | --latest]   (the job whose colonies count)
    reeflift client inventory SITE_ID [--job-id J]
    reeflift client compare FROM_SURVEY TO_SURVEY [--method surface|area] [--wait]   (a compare job on TO_SURVEY)
    reeflift client changes SITE_ID --from FROM_SURVEY --to TO_SURVEY
    reeflift client edits (confirm|reject) SURVEY_ID COLONY_ID... | edits reclassify SURVEY_ID CLASS COLONY_ID...
    reeflift client edits merge SURVEY_ID COLONY_ID COLONY_ID... [--class-name N] | edits undo EDIT_ID
    reeflift client edits history (--survey-id ID | --colony-id ID) | edits queue SURVEY_ID [--all] [--limit N]

Exit status: 0 done; 1 the API refused the request (its answer is printed); 2 a problem on this side (the API
unreachable, bad --params JSON, a missing file, a closed output pipe), in one line.
    reeflift client report JOB_ID [--markdown]
"""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import json
import os
import sys
from itertools import islice

from core.units import UNIT_SUFFIX


def _client(args):
    from services.client import Client

    return Client(args.url, args.key)


def _print(obj) -> None:
    print(json.dumps(obj, indent=2, default=str))
    sys.stdout.flush()  # a closed pipe fails here, inside `_run`, not at interpreter exit


def _fail(message: str) -> int:
    print(f"reeflift client: {message}", file=sys.stderr)
    return 2


class UsageError(Exception):
    """A bad argument value, found before anything is sent."""


def wait_with_bar(c, job_id: int, poll: float = 0.5, stream=sys.stderr) -> dict:
    from services.client import progress_bar

    tty = stream.isatty()
    last = {"line": None}

    def show(job):
        line = progress_bar(job)
        if line != last["line"]:
            stream.write(("\r" + line + " " * 8) if tty else line + "\n")
            stream.flush()
            last["line"] = line

    job = c.wait_job(job_id, poll=poll, on_update=show)
    if tty:
        stream.write("\n")
    return job


def _run(args) -> int:
    import httpx

    from services.client import ApiError

    c = _client(args)
    try:
        return int(args.action(c, args) or 0)
    except ApiError as exc:
        print(f"reeflift client: {exc}", file=sys.stderr)
        return 1
    except UsageError as exc:
        return _fail(str(exc))
    except httpx.TransportError as exc:  # refused, unresolvable, timed out, dropped
        return _fail(f"cannot reach the API at {c.url}: {type(exc).__name__}: {exc}".rstrip(": "))
    except BrokenPipeError:
        # the reader went away (`| head`): what it read is what it wanted, so stop quietly as `cat` would
        # (exit 128 + SIGPIPE); stdout to /dev/null so that Python's own flush at exit does not fail too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:  # a file named on the command line
        name = exc.filename if exc.filename is not None else ""
        return _fail(f"{name}: {exc.strerror or exc}" if name else f"{type(exc).__name__}: {exc}")
    finally:
        c.close()


def _sites_create(c, a):
    _print(c.create_site(a.name, region=a.region, latitude=a.latitude, longitude=a.longitude))


def _sites_list(c, a):
    _print(c.list_sites())


def _surveys_create(c, a):
    _print(c.create_survey(a.site_id, a.name, a.date, notes=a.notes, metres_per_unit=a.metres_per_unit,
                           plot=a.plot))


def _surveys_scale(c, a):
    from core.units import check_metres_per_unit

    try:
        scale = None if a.metres_per_unit == "unknown" else check_metres_per_unit(a.metres_per_unit, "scale")
    except ValueError as exc:
        print(f"reeflift client: {exc}", file=sys.stderr)
        return 2
    s = c.update_survey(a.survey_id, metres_per_unit=scale)
    print(f"survey {s['id']}: " + (f"{s['metres_per_unit']:g} m per mesh unit (colony figures in m)"
                                   if s["metres_per_unit"] is not None else "scale unknown (colony figures in model units)"))


def _surveys_list(c, a):
    _print(c.list_surveys(a.site_id))


def _surveys_summary(c, a):
    _print(c.survey_summary(a.survey_id))


def _upload(c, a):
    sid = a.survey_id
    done = []
    if a.survey_dir:
        try:
            c.upload_survey(sid, a.survey_dir, chunk=a.chunk, frame=a.frame, log=lambda s: print(f"uploading {s}"))
        except (FileNotFoundError, ValueError) as exc:
            print(f"reeflift client: {exc}", file=sys.stderr)
            return 2
    if a.mesh:
        done.append(("mesh", c.upload_mesh(sid, a.mesh, a.labels, chunk=a.chunk, frame=a.frame)))
    if a.cameras:
        try:
            done.append(("cameras", c.upload_cameras(sid, a.cameras, chunk=a.chunk, frame=a.frame)))
        except FileNotFoundError as exc:
            print(f"reeflift client: {exc}", file=sys.stderr)
            return 2
    if a.images:
        for r in c.upload_images(sid, a.images):
            done.append(("images", r))
    if a.annotations:
        done.append(("annotations", c.upload_annotations(sid, a.annotations)))
    for spec in a.detections or []:
        name, sep, path = spec.partition("=")
        if not sep:
            print(f"reeflift client: --detections wants NAME=FILE, not {spec!r}", file=sys.stderr)
            return 2
        done.append((f"detections {name}", c.upload_detections(sid, name, path)))
    if a.truth:
        done.append(("truth", c.upload_truth(sid, a.truth)))
    if a.split:
        done.append(("split", c.upload_split(sid, a.split)))
    for what, r in done:
        n = len(r.get("files", [])) if isinstance(r, dict) else 0
        warn = r.get("warnings", []) if isinstance(r, dict) else []
        print(f"{what}: {n} file(s)" + (f"; warnings: {'; '.join(warn)}" if warn else ""))
    if not done and not a.survey_dir:
        print("nothing to upload (see --help)", file=sys.stderr)
        return 2


def _jobs_submit(c, a):
    try:
        params = json.loads(a.params) if a.params else {}
    except ValueError as exc:
        raise UsageError(f"--params is not JSON: {exc}") from None
    if not isinstance(params, dict):
        raise UsageError(f"--params must be a JSON object, not {type(params).__name__}")
    return _submitted(c, c.submit_job(a.survey_id, a.kind, params), a.wait)


def _submitted(c, job: dict, wait: bool):
    """Print the queued job, or with `wait` show its progress and exit 0 when it succeeded."""
    if wait:
        job = wait_with_bar(c, job["id"])
        _print({k: job[k] for k in ("id", "state", "error", "progress", "stage")})
        return 0 if job["state"] == "succeeded" else 1
    _print(job)


def _jobs_wait(c, a):
    job = wait_with_bar(c, a.job_id, poll=a.poll)
    _print({k: job[k] for k in ("id", "state", "error", "started_at", "finished_at")})
    return 0 if job["state"] == "succeeded" else 1


def _jobs_get(c, a):
    _print(c.job(a.job_id))


def _jobs_list(c, a):
    _print(c.list_jobs(a.survey_id, a.state))


def _jobs_cancel(c, a):
    _print(c.cancel_job(a.job_id))


def _jobs_retry(c, a):
    _print(c.retry_job(a.job_id))


def _colonies_list(c, a):
    from services.client import PAGE

    page = min(a.limit, PAGE) if a.limit else PAGE  # no more fetched than asked for
    rows = list(islice(c.colonies(survey_id=a.survey_id, class_name=a.class_name, job_id=a.job_id, limit=page),
                       a.limit or None))
    if a.json:
        _print(rows)
        return
    # Units in the header when every row shares them; colonies of surveys without a scale are in model units,
    # never "m", so rows of mixed surveys say their unit each.
    kinds = {r.get("units", "model") for r in rows}
    one = next(iter(kinds)) if len(kinds) == 1 else None
    head = (lambda name, p: f"{name} ({one}{UNIT_SUFFIX[p]})") if one else (lambda name, p: name)
    print(f"{'id':>8} {'survey':>6} {'class':<22} {'score':>6} {head('planar area', 2):>19} "
          f"{head('surface area', 2):>20} {head('height', 1):>12}" + ("" if one else "  units"))
    unknown = set()
    for r in rows:
        units = r.get("units", "model")
        if units != "m":
            unknown.add(r["survey_id"])
        print(f"{r['id']:>8} {r['survey_id']:>6} {r['class_name'][:22]:<22} {r['score']:>6.2f} "
              f"{r['planar_area']:>19.4f} {r['surface_area']:>20.4f} {r['height']:>12.3f}"
              + ("" if one else f"  {units}^2, {units}^2, {units}"))
    for sid in sorted(unknown):
        print(f"warning: survey {sid}: scale unknown: figures in model units, not metres "
              f"(reeflift client surveys scale {sid} S)", file=sys.stderr)


def _inventory(c, a):
    inv = c.inventory(a.site_id, job_id=a.job_id)
    if a.json:
        _print(inv)
        return
    print(format_inventory(inv))


def format_inventory(inv: dict) -> str:
    """The site inventory as a table per survey (counts, areas with their unit) and the changes between them."""
    lines = []
    for sv in inv.get("surveys", []):
        u = sv.get("units") or inv.get("units") or "model"
        lines.append(f"survey {sv['survey_id']} '{sv['name']}' ({sv['date']}): {sv['count']} colonies, planar area "
                     f"{sv.get('planar_area') or 0:.4g} {u}^2, surface area {sv.get('surface_area') or 0:.4g} {u}^2"
                     + ("" if sv.get("job_id") is None else f" (job {sv['job_id']})"))
        if sv.get("classes"):
            lines.append(f"  {'class':<22} {'colonies':>8} {'planar area (' + u + '^2)':>20} "
                         f"{'surface area (' + u + '^2)':>21}")
            for r in sv["classes"]:
                lines.append(f"  {r['class_name'][:22]:<22} {r['count']:>8} {r.get('planar_area') or 0:>20.4f} "
                             f"{r.get('surface_area') or 0:>21.4f}")
    if not inv.get("surveys"):
        lines.append("no surveys")
    for st in inv.get("changes", []):
        u = st.get("units")
        area = "" if st.get("planar_area_change") is None else f", planar area {st['planar_area_change']:+.4g} {u}^2"
        if st.get("compared"):
            what = f"{st['births']} born, {st['deaths']} dead (compare job {st['compare_job_id']})"
        else:
            what = "not compared"
        lines.append(f"survey {st['from_survey']} -> {st['to_survey']}: {what}; net {st['count_change']:+d} colonies{area}"
                     + "".join(f"; {n}" for n in st.get("notes", [])))
    return "\n".join(lines)


def format_changes(ch: dict) -> str:
    """One compare's registration, counts by type and transitions, areas in the earlier survey's units."""
    u = ch.get("units", "model")
    reg = ch.get("registration") or {}
    rms = reg.get("residual_rms")
    lines = [f"survey {ch['from_survey']} -> {ch['to_survey']} (compare job {ch['job_id']}, method {ch['method']}"
             + ("" if ch.get("current") else "; no longer both surveys' current results") + ")",
             f"registration: {reg.get('method') or '?'}, residual "
             + ("unknown" if rms is None else f"{rms:.4g} {u} RMS"),
             "counts: " + ", ".join(f"{n} {k}" for k, n in sorted((ch.get("counts") or {}).items()))]
    lines.append(f"{'type':<8} {'class':<22} {'before':<14} {'after':<14} {'area before (' + u + '^2)':>20} "
                 f"{'after (' + u + '^2)':>14}")
    for t in ch.get("transitions", []):
        ids = lambda xs: ",".join(str(x) for x in xs) or "-"  # noqa: E731
        lines.append(f"{t['type']:<8} {t['class_name'][:22]:<22} {ids(t['colonies_a']):<14} {ids(t['colonies_b']):<14} "
                     f"{t['area_a']:>20.4f} {t['area_b']:>14.4f}")
    lines += [f"warning: {w}" for w in ch.get("warnings", [])]
    return "\n".join(lines)


def _compare(c, a):
    return _submitted(c, c.compare(a.from_survey, a.to_survey, method=a.method, threshold=a.threshold, tol=a.tol),
                      a.wait)


def _changes(c, a):
    ch = c.changes(a.site_id, a.from_survey, a.to_survey)
    if a.json:
        _print(ch)
        return
    print(format_changes(ch))


def _surveys_current(c, a):
    if a.latest:
        _print(c.set_current_result(a.survey_id, None))
    elif a.job_id is not None:
        _print(c.set_current_result(a.survey_id, a.job_id))
    else:
        _print(c.current_result(a.survey_id))


def _edit(c, a):
    _print(c.edit(a.survey_id, a.kind, c.refs(a.colony_ids), class_name=getattr(a, "class_name", None),
                  note=a.note))


def _edits_undo(c, a):
    _print(c.undo_edit(a.edit_id))


def _edits_history(c, a):
    if (a.survey_id is None) == (a.colony_id is None):
        raise UsageError("edits history: give --survey-id or --colony-id")
    for e in c.edits(survey_id=a.survey_id, colony_id=a.colony_id):
        ids = [x["id"] for x in e["before"]], [x["id"] for x in e["after"]]
        print(f"edit {e['id']}  {e['created_at']}  {e['kind']:<10} {ids[0]} -> {ids[1]}  key {e['key_id']} "
              f"({e['lab']}){'  UNDONE ' + e['undone_at'] if e['undone_at'] else ''}")


def _edits_queue(c, a):
    q = c.review_queue(a.survey_id, status="all" if a.all else None, limit=a.limit)
    p = q["progress"]
    print(f"{p['reviewed']} of {p['total']} reviewed")
    for col in q["items"]:
        doubts = ", ".join(d["text"] for d in col.get("doubts") or [])
        conf = "-" if col.get("confidence") is None else f"{col['confidence']:.2f}"
        print(f"colony {col['id']} v{col['version']}  {col['class_name']:<20} confidence {conf}  {doubts}")


def _report(c, a):
    if a.markdown:
        print(c.report_markdown(a.job_id))
    else:
        rep = c.report(a.job_id)
        scope = ((rep.get("report") or {}).get("scope") or {}).get("line")
        print(scope or "Scope: not recorded (a report from before scopes were kept)")
        _print(rep)


class _JobKinds:
    """The job kinds the API accepts (services/jobkinds.py) as argparse choices, looked up when argparse first
    asks (`--kind` given, help, an error): the registry imports pydantic and every params model, about 0.6 s
    that `reeflift --help` and the other commands should not pay."""

    def __iter__(self):
        from services.jobkinds import PUBLIC_KINDS

        return iter(PUBLIC_KINDS)

    def __contains__(self, kind) -> bool:
        return kind in tuple(self)


def register(subparsers) -> None:
    p = subparsers.add_parser("client", help="talk to a reeflift API over HTTP (sites, uploads, jobs, colonies)")
    p.add_argument("--url", default=None, help="API base URL (default REEFLIFT_URL or http://127.0.0.1:8000)")
    p.add_argument("--key", default=None, help="API key (default REEFLIFT_API_KEY)")
    sub = p.add_subparsers(dest="client_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    def cmd(parent, name, fn, help_):
        q = parent.add_parser(name, help=help_)
        q.set_defaults(func=_run, action=fn)
        return q

    sites = sub.add_parser("sites", help="sites").add_subparsers(metavar="ACTION")
    q = cmd(sites, "create", _sites_create, "create a site")
    q.add_argument("name")
    q.add_argument("--region")
    q.add_argument("--latitude", type=float)
    q.add_argument("--longitude", type=float)
    cmd(sites, "list", _sites_list, "list sites")

    surveys = sub.add_parser("surveys", help="surveys").add_subparsers(metavar="ACTION")
    q = cmd(surveys, "create", _surveys_create, "create a survey of a site")
    q.add_argument("site_id", type=int)
    q.add_argument("name")
    q.add_argument("date", help="YYYY-MM-DD")
    q.add_argument("--notes")
    q.add_argument("--plot", help="the plot the survey covers, as the lab names it (on every exported row)")
    q.add_argument("--metres-per-unit", type=float, default=None, metavar="S",
                   help="metres per mesh unit (default: the camera file's scale, else unknown)")
    q = cmd(surveys, "scale", _surveys_scale, "set (or clear) a survey's metres per mesh unit")
    q.add_argument("survey_id", type=int)
    q.add_argument("metres_per_unit", metavar="S", help="metres per mesh unit, or `unknown`")
    q = cmd(surveys, "list", _surveys_list, "list surveys")
    q.add_argument("--site-id", type=int)
    q = cmd(surveys, "summary", _surveys_summary, "what a survey has and what each job kind still needs")
    q.add_argument("survey_id", type=int)
    q = cmd(surveys, "current", _surveys_current,
            "the survey's current result (the job whose colonies the inventory counts); --job-id picks another")
    q.add_argument("survey_id", type=int)
    pick = q.add_mutually_exclusive_group()
    pick.add_argument("--job-id", type=int, help="make this succeeded pipeline job the current result")
    pick.add_argument("--latest", action="store_true", help="back to the default: the latest succeeded job")

    q = cmd(sub, "upload", _upload, "upload survey files")
    q.add_argument("survey_id", type=int)
    q.add_argument("--survey-dir", metavar="DIR", help="a whole survey folder (mesh, cameras, images/, annotations, "
                                                     "split, truth/); without a mesh or camera file its one .psz "
                                                     "gives them (--chunk)")
    q.add_argument("--mesh")
    q.add_argument("--labels")
    q.add_argument("--cameras", help="Metashape XML or project archive (.psz), camera JSON, a zip/tar of a COLMAP "
                                     "model, or a COLMAP model folder (sent as an archive)")
    q.add_argument("--chunk", metavar="LABEL", help="chunk of a .psz given as --cameras or --mesh or found in "
                                                    "--survey-dir (default: its active chunk)")
    q.add_argument("--frame", type=int, metavar="ID", help="frame of a multi-frame chunk of that .psz (its id)")
    q.add_argument("--images", help="a folder of images or one zip/tar archive")
    q.add_argument("--annotations")
    q.add_argument("--detections", action="append", metavar="NAME=FILE", help="a COCO results file (repeatable)")
    q.add_argument("--truth", metavar="DIR", help="folder with face_colony.npy, face_labels.npy, colonies.json")
    q.add_argument("--split", metavar="FILE")

    jobs = sub.add_parser("jobs", help="jobs").add_subparsers(metavar="ACTION")
    q = cmd(jobs, "submit", _jobs_submit, "submit a job")
    q.add_argument("survey_id", type=int)
    q.add_argument("--kind", required=True, choices=_JobKinds(), metavar="KIND", help="one of %(choices)s")
    q.add_argument("--params", default=None, help='JSON, e.g. \'{"detections": "yolo", "method": "consensus"}\'')
    q.add_argument("--wait", action="store_true", help="show progress until the job finishes")
    q = cmd(jobs, "wait", _jobs_wait, "progress bar until the job finishes (exit 0 if it succeeded)")
    q.add_argument("job_id", type=int)
    q.add_argument("--poll", type=float, default=0.5)
    for name, fn, h in (("get", _jobs_get, "a job's status"), ("cancel", _jobs_cancel, "cancel a job"),
                        ("retry", _jobs_retry, "retry a failed or cancelled job")):
        cmd(jobs, name, fn, h).add_argument("job_id", type=int)
    q = cmd(jobs, "list", _jobs_list, "list jobs")
    q.add_argument("--survey-id", type=int)
    q.add_argument("--state")

    colonies = sub.add_parser("colonies", help="colonies").add_subparsers(metavar="ACTION")
    q = cmd(colonies, "list", _colonies_list, "list colonies")
    q.add_argument("--survey-id", type=int)
    q.add_argument("--job-id", type=int, help="this job's colonies (default: the survey's current result)")
    q.add_argument("--class-name")
    q.add_argument("--limit", type=int, default=0)
    q.add_argument("--json", action="store_true")

    q = cmd(sub, "inventory", _inventory, "per-site inventory (each survey's current result)")
    q.add_argument("site_id", type=int)
    q.add_argument("--job-id", type=int, help="count this job's colonies instead of the current results")
    q.add_argument("--json", action="store_true", help="the API's JSON instead of the tables")
    q = cmd(sub, "compare", _compare, "submit a compare job: what happened to each colony between two surveys")
    q.add_argument("from_survey", type=int, help="the earlier survey")
    q.add_argument("to_survey", type=int, help="the later survey of the same site (the job runs on it)")
    q.add_argument("--method", choices=("surface", "area"), default=None)
    q.add_argument("--threshold", type=float, default=None, help="with --method area: TagLab's ratio (1.05)")
    q.add_argument("--tol", type=float, default=None, help="surface overlap distance (mesh units, 0.03)")
    q.add_argument("--wait", action="store_true", help="show progress until the job finishes")
    edits = sub.add_parser("edits", help="review a survey's colonies (docs/review.md)").add_subparsers(
        metavar="ACTION")
    for kind, h in (("confirm", "confirm colonies"), ("reject", "reject colonies (false positives)"),
                    ("reclassify", "give colonies another class"), ("merge", "merge colonies into one")):
        q = cmd(edits, kind, _edit, h)
        q.set_defaults(kind=kind)
        q.add_argument("survey_id", type=int)
        if kind == "reclassify":
            q.add_argument("class_name")
        q.add_argument("colony_ids", type=int, nargs="+", metavar="COLONY_ID")
        if kind == "merge":
            q.add_argument("--class-name", default=None, help="the merged colony's class (default: the largest's)")
        q.add_argument("--note")
    cmd(edits, "undo", _edits_undo, "undo an edit").add_argument("edit_id", type=int)
    q = cmd(edits, "history", _edits_history, "the edits of a survey or of one colony, newest first")
    q.add_argument("--survey-id", type=int)
    q.add_argument("--colony-id", type=int)
    q = cmd(edits, "queue", _edits_queue, "the review queue: most doubtful colonies first")
    q.add_argument("survey_id", type=int)
    q.add_argument("--all", action="store_true", help="reviewed colonies too")
    q.add_argument("--limit", type=int, default=20)
    q = cmd(sub, "changes", _changes, "the transitions of the latest compare job of two surveys")
    q.add_argument("site_id", type=int)
    q.add_argument("--from", dest="from_survey", type=int, required=True, help="the earlier survey")
    q.add_argument("--to", dest="to_survey", type=int, required=True, help="the later survey")
    q.add_argument("--json", action="store_true", help="the API's JSON instead of the tables")
    q = cmd(sub, "report", _report, "a job's evaluation report")
    q.add_argument("job_id", type=int)
    q.add_argument("--markdown", action="store_true")
