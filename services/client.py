"""A small HTTP client for the reeflift API (httpx), used by `reeflift client` and `reeflift demo`.

    from services.client import Client
    c = Client("http://127.0.0.1:8000", "rl_...")
    site = c.create_site("Looe Key")
    survey = c.create_survey(site["id"], "2024 spring", "2024-05-01")
    c.upload_survey(survey["id"], "/data/survey", detections={"yolo": "/data/yolo.json"})
    job = c.submit_job(survey["id"], "pipeline", {"detections": "yolo", "method": "consensus"})
    job = c.wait_job(job["id"])
"""
from __future__ import annotations

import contextlib
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import httpx

from services.settings import Settings

API = "/api/v1"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
FINISHED = ("succeeded", "failed", "cancelled")
PAGE = 1000  # items per page when walking a list: the API's largest page, the fewest round trips


class ApiError(RuntimeError):
    """extra: the answer's other fields (a 409's `newer_edit`, `dependants` or `edits`)."""

    def __init__(self, status: int, detail: Any, method: str, path: str, extra: dict | None = None):
        self.status = status
        self.detail = detail
        self.extra = extra or {}
        more = "".join(f"; {k}: {v}" for k, v in self.extra.items())
        super().__init__(f"{method} {path}: HTTP {status}: {detail}{more}")


class Client:
    def __init__(self, url: str | None = None, key: str | None = None, timeout: float = 300.0,
                 transport: httpx.BaseTransport | None = None):
        settings = Settings()  # read now, not cached: a client may be made after the environment changed
        self.url = (url or settings.url).rstrip("/")
        self.key = key or settings.api_key
        headers = {"Authorization": f"Bearer {self.key}"} if self.key else {}
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=httpx.Timeout(timeout, connect=10.0),
                                 transport=transport)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- plumbing -----------------------------------------------------------------------------------
    def request(self, method: str, path: str, **kw) -> Any:
        full = path if path in ("/health", "/ready") or path.startswith(API) else API + path
        r = self.http.request(method, full, **kw)
        if r.status_code >= 400:
            extra = {}
            try:
                body = r.json()
                detail = body.get("detail", r.text)
                extra = {k: v for k, v in body.items() if k != "detail"}
            except Exception:  # noqa: BLE001
                detail = r.text
            raise ApiError(r.status_code, detail, method, full, extra)
        if r.status_code == 204 or not r.content:
            return None
        ctype = r.headers.get("content-type", "")
        return r.json() if "json" in ctype else r.text

    def get(self, path: str, **params) -> Any:
        return self.request("GET", path, params={k: v for k, v in params.items() if v is not None})

    def post(self, path: str, json: Any = None, **kw) -> Any:
        return self.request("POST", path, json=json, **kw)

    def _files(self, method: str, path: str, fields: dict[str, Path | None | list[Path]], params=None,
               data: dict[str, str] | None = None) -> Any:
        with contextlib.ExitStack() as stack:
            files = []
            for name, value in fields.items():
                if value is None:
                    continue
                for p in (value if isinstance(value, list) else [value]):
                    p = Path(p)
                    files.append((name, (p.name, stack.enter_context(open(p, "rb")), "application/octet-stream")))
            return self.request(method, path, files=files, params=params, data=data or None)

    # -- resources ----------------------------------------------------------------------------------
    def health(self) -> dict:
        return self.request("GET", "/health")

    def create_site(self, name: str, region: str | None = None, latitude: float | None = None,
                    longitude: float | None = None) -> dict:
        body = {k: v for k, v in dict(name=name, region=region, latitude=latitude, longitude=longitude).items()
                if v is not None}
        return self.post("/sites", body)

    def pages(self, path: str, limit: int = PAGE, **params) -> Iterator[dict]:
        """Every item of a list, following its pages' `next_cursor` to the last (one page would silently stop at
        its limit); every list the API answers is a page `{items, next_cursor}`."""
        while True:
            page = self.get(path, limit=limit, **params)
            yield from page["items"]
            if page["next_cursor"] is None:
                return
            params["cursor"] = page["next_cursor"]

    def list_sites(self, region: str | None = None) -> list[dict]:
        return list(self.pages("/sites", region=region))

    def create_survey(self, site_id: int, name: str, date: str, notes: str | None = None,
                      metres_per_unit: float | None = None, plot: str | None = None) -> dict:
        body = {"name": name, "date": date, **({"notes": notes} if notes else {}), **({"plot": plot} if plot else {}),
                **({"metres_per_unit": metres_per_unit} if metres_per_unit is not None else {})}
        return self.post(f"/sites/{site_id}/surveys", body)

    def update_survey(self, survey_id: int, **fields) -> dict:
        """PATCH /surveys/{id}, e.g. update_survey(3, metres_per_unit=0.25) (None clears the scale)."""
        return self.request("PATCH", f"/surveys/{survey_id}", json=fields)

    def list_surveys(self, site_id: int | None = None, include_archived: bool | None = None) -> list[dict]:
        return list(self.pages("/surveys", site_id=site_id, include_archived=include_archived))

    def files(self, survey_id: int, kind: str | None = None) -> list[dict]:
        """The survey's uploaded files, in upload order (`kind`: mesh, cameras, image, ...)."""
        return list(self.pages(f"/surveys/{survey_id}/files", kind=kind))

    def survey_summary(self, survey_id: int) -> dict:
        return self.get(f"/surveys/{survey_id}/summary")

    # -- uploads ------------------------------------------------------------------------------------
    def upload_mesh(self, survey_id: int, mesh: str | Path, labels: str | Path | None = None,
                    chunk: str | None = None, frame: int | None = None) -> dict:
        """A mesh file, or a Metashape .psz whose chunk (`chunk`, default the active one; `frame`: its frame
        id, for a multi-frame chunk) has a mesh."""
        return self._files("PUT", f"/surveys/{survey_id}/mesh", {"file": Path(mesh),
                                                                  "labels": Path(labels) if labels else None},
                           data=_project_fields(chunk, frame))

    def upload_cameras(self, survey_id: int, path: str | Path, chunk: str | None = None,
                       frame: int | None = None) -> dict:
        """A camera file (Metashape XML or .psz, camera JSON, or a zip/tar of a COLMAP model), or a COLMAP
        model folder (cameras + images, .txt or .bin, in it or in sparse/0), sent as a tar archive.
        `chunk`: the chunk label of a .psz (default: its active chunk), `frame` its frame id."""
        path = Path(path)
        if not path.is_dir():
            return self._files("PUT", f"/surveys/{survey_id}/cameras", {"file": path},
                               data=_project_fields(chunk, frame))
        files = colmap_model_files(path)
        with tempfile.TemporaryDirectory() as tmp:
            arc = Path(tmp) / f"{path.resolve().name or 'colmap'}.tar"
            with tarfile.open(arc, "w") as tf:
                for p in files:
                    tf.add(p, arcname=p.name)
            return self._files("PUT", f"/surveys/{survey_id}/cameras", {"file": arc})

    def upload_images(self, survey_id: int, source: str | Path, batch: int = 200) -> list[dict]:
        """A folder (sent as one tar archive per `batch` images) or an archive file."""
        source = Path(source)
        if source.is_file():
            return [self._files("POST", f"/surveys/{survey_id}/images", {"archive": source})]
        images = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise FileNotFoundError(f"no images in {source}")
        out = []
        for i in range(0, len(images), batch):
            with tempfile.TemporaryDirectory() as tmp:
                arc = Path(tmp) / "images.tar"
                with tarfile.open(arc, "w") as tf:
                    for p in images[i:i + batch]:
                        tf.add(p, arcname=p.name)
                out.append(self._files("POST", f"/surveys/{survey_id}/images", {"archive": arc}))
        return out

    def upload_annotations(self, survey_id: int, path: str | Path) -> dict:
        return self._files("PUT", f"/surveys/{survey_id}/annotations", {"file": Path(path)})

    def upload_split(self, survey_id: int, path: str | Path) -> dict:
        return self._files("PUT", f"/surveys/{survey_id}/split", {"file": Path(path)})

    def upload_detections(self, survey_id: int, name: str, path: str | Path) -> dict:
        return self._files("POST", f"/surveys/{survey_id}/detections", {"file": Path(path)}, params={"name": name})

    def upload_checkpoint(self, survey_id: int, kind: str, path: str | Path) -> dict:
        return self._files("PUT", f"/surveys/{survey_id}/checkpoints", {"file": Path(path)}, params={"kind": kind})

    def upload_truth(self, survey_id: int, folder: str | Path) -> dict:
        folder = Path(folder)
        fields = {"face_colony": folder / "face_colony.npy", "face_labels": folder / "face_labels.npy",
                  "colonies": folder / "colonies.json"}
        return self._files("PUT", f"/surveys/{survey_id}/truth", {k: v for k, v in fields.items() if v.exists()})

    def upload_survey(self, survey_id: int, folder: str | Path, detections: dict[str, str | Path] | None = None,
                      truth: bool = True, log: Callable[[str], None] | None = None, chunk: str | None = None,
                      frame: int | None = None) -> None:
        """Upload a survey folder (the layout `reeflift synth` writes) file by file. Without a mesh or camera
        file the folder's one Metashape archive (.psz) gives them; `chunk`: its chunk (default: the active one)."""
        folder = Path(folder)
        say = log or (lambda s: None)
        mesh = next((folder / n for n in ("mesh.ply", "mesh.obj", "mesh.off") if (folder / n).exists()), None)
        cams = next((folder / n for n in ("cameras.xml", "cameras.json", "cameras.txt") if (folder / n).exists()), None)
        missing = " or ".join(w for w, f in (("mesh (mesh.ply|obj|off)", mesh),
                                             ("cameras (cameras.xml|json|txt)", cams)) if f is None)
        project = folder_project(folder, missing) if missing else None
        if (chunk is not None or frame is not None) and project is None:
            raise ValueError(f"{folder}: a chunk is chosen in a Metashape project (.psz), and the folder's mesh "
                             "and cameras are other files")
        mesh, cams = mesh or project, cams or project
        labels = next((folder / n for n in ("labels.npy", "labels.txt", "labels.csv") if (folder / n).exists()), None)
        say(f"mesh {mesh.name}")
        self.upload_mesh(survey_id, mesh, labels, chunk=chunk if mesh == project else None,
                         frame=frame if mesh == project else None)
        say(f"cameras {cams.name}")
        self.upload_cameras(survey_id, cams, chunk=chunk if cams == project else None,
                            frame=frame if cams == project else None)
        say("images")
        self.upload_images(survey_id, folder / "images")
        if (folder / "annotations.json").exists():
            say("annotations")
            self.upload_annotations(survey_id, folder / "annotations.json")
        if (folder / "split.json").exists():
            say("split")
            self.upload_split(survey_id, folder / "split.json")
        if truth and (folder / "truth").is_dir():
            say("truth")
            self.upload_truth(survey_id, folder / "truth")
        for name, path in (detections or {}).items():
            say(f"detections {name}")
            self.upload_detections(survey_id, name, path)

    # -- jobs ---------------------------------------------------------------------------------------
    def submit_job(self, survey_id: int, kind: str, params: dict | None = None, carry_edits: bool | None = None
                   ) -> dict:
        """carry_edits: what becomes of the current result's reviewers' edits (pipeline jobs; see edit())."""
        body = {"kind": kind, "params": params or {}}
        if carry_edits is not None:
            body["carry_edits"] = carry_edits
        return self.post(f"/surveys/{survey_id}/jobs", body)

    def job(self, job_id: int) -> dict:
        return self.get(f"/jobs/{job_id}")

    def compare(self, from_survey: int, to_survey: int, **params) -> dict:
        """Submit a compare job: it runs on the later survey (`to_survey`) and names the earlier."""
        return self.submit_job(to_survey, "compare", {"from_survey": from_survey,
                                                      **{k: v for k, v in params.items() if v is not None}})

    def list_jobs(self, survey_id: int | None = None, state: str | None = None, kind: str | None = None
                  ) -> list[dict]:
        """Jobs newest first."""
        return list(self.pages("/jobs", survey_id=survey_id, state=state, kind=kind))

    def cancel_job(self, job_id: int) -> dict:
        return self.post(f"/jobs/{job_id}/cancel")

    def retry_job(self, job_id: int) -> dict:
        return self.post(f"/jobs/{job_id}/retry")

    def wait_job(self, job_id: int, poll: float = 0.5, timeout: float | None = None,
                 on_update: Callable[[dict], None] | None = None) -> dict:
        t0 = time.monotonic()
        while True:
            job = self.job(job_id)
            if on_update is not None:
                on_update(job)
            if job["state"] in FINISHED:
                return job
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise TimeoutError(f"job {job_id} still {job['state']} after {timeout} s")
            time.sleep(poll)

    # -- results ------------------------------------------------------------------------------------
    def colonies(self, **filters) -> Iterator[dict]:
        """All colonies matching the filters, page after page (lazily: stop early to fetch less)."""
        return self.pages("/colonies", **filters)

    def inventory(self, site_id: int, **params) -> dict:
        return self.get(f"/sites/{site_id}/inventory", **params)

    def changes(self, site_id: int, from_survey: int, to_survey: int) -> dict:
        """The transitions of the latest succeeded compare job of the pair."""
        return self.get(f"/sites/{site_id}/changes", **{"from": from_survey, "to": to_survey})

    def current_result(self, survey_id: int) -> dict:
        return self.get(f"/surveys/{survey_id}/current")

    def set_current_result(self, survey_id: int, job_id: int | None, carry_edits: bool | None = None) -> dict:
        """Make `job_id` (a succeeded pipeline job of the survey) its current result; None: back to the latest.
        carry_edits: true re-applies the old result's reviewers' edits, false leaves them with it."""
        body = {"job_id": job_id}
        if carry_edits is not None:
            body["carry_edits"] = carry_edits
        return self.request("PUT", f"/surveys/{survey_id}/current", json=body)

    # -- review (docs/review.md) --------------------------------------------------------------------
    def edit(self, survey_id: int, kind: str, colonies: list[dict] | None = None, **fields) -> dict:
        """One edit of the survey's current result: kind confirm|reject|reclassify|merge|split|add|reshape;
        colonies [{"id", "version"}]; fields class_name, parts, cut, faces, box, add_faces, remove_faces, note."""
        body = {"kind": kind, "colonies": colonies or [], **{k: v for k, v in fields.items() if v is not None}}
        return self.post(f"/surveys/{survey_id}/edits", body)

    def refs(self, colony_ids: list[int]) -> list[dict]:
        """[{"id", "version"}] of colonies as they are now (an edit sent with them fails if they change first)."""
        return [{"id": int(i), "version": self.get(f"/colonies/{int(i)}")["version"]} for i in colony_ids]

    def edits(self, survey_id: int | None = None, colony_id: int | None = None) -> Iterator[dict]:
        """The edits of a survey (or those of one colony), newest first."""
        return self.pages(f"/colonies/{colony_id}/history" if colony_id is not None else f"/surveys/{survey_id}/edits")

    def undo_edit(self, edit_id: int) -> dict:
        return self.post(f"/edits/{edit_id}/undo")

    def review_queue(self, survey_id: int, **params) -> dict:
        """One page of the queue with the review's progress: {items, next_cursor, progress}."""
        return self.get(f"/surveys/{survey_id}/review", **{k: v for k, v in params.items() if v is not None})

    def reports(self, survey_id: int | None = None) -> list[dict]:
        """The lab's evaluation reports, oldest first."""
        return list(self.pages("/reports", survey_id=survey_id))

    def report(self, job_id: int) -> dict:
        return self.get(f"/reports/{job_id}")

    def report_markdown(self, job_id: int) -> str:
        return self.get(f"/reports/{job_id}/markdown")


def colmap_model_files(folder: Path) -> list[Path]:
    """cameras.X and images.X (X = txt or bin) of the COLMAP model in `folder`, `folder/sparse/0` or
    `folder/sparse`; FileNotFoundError naming what is missing."""
    for d in (folder, folder / "sparse" / "0", folder / "sparse"):
        for ext in ("txt", "bin"):
            pair = [d / f"cameras.{ext}", d / f"images.{ext}"]
            if all(p.is_file() for p in pair):
                return pair
    raise FileNotFoundError(f"{folder}: no COLMAP model (cameras.txt + images.txt or cameras.bin + images.bin) "
                            "in it, in sparse/0 or in sparse")


def folder_project(folder: Path, missing: str) -> Path:
    """The folder's one Metashape project archive (.psz), for what it has no file for (`missing`, for the
    message); FileNotFoundError when it has none or several (a .psx project is a file plus a folder: the API
    takes it packed as one .psz)."""
    files = sorted(p for p in folder.iterdir() if p.is_file()) if folder.is_dir() else []
    archives = [p for p in files if p.suffix.lower() == ".psz"]
    if len(archives) == 1:
        return archives[0]
    if archives:
        raise FileNotFoundError(f"{folder}: no {missing}, and {len(archives)} Metashape projects "
                                f"({', '.join(p.name for p in archives)}): upload one with --mesh/--cameras")
    psx = [p.name for p in files if p.suffix.lower() == ".psx"]
    hint = f"; {psx[0]} is a .psx project: save it as one .psz archive to upload it" if psx else ""
    raise FileNotFoundError(f"{folder}: no {missing} and no Metashape project (.psz) to take it from{hint}")


def progress_bar(job: dict, width: int = 30) -> str:
    f = float(job.get("progress") or 0.0)
    n = int(round(f * width))
    # the stage only while the job runs: a finished job's last stage name ("done", "store") says nothing more
    stage = (job.get("stage") or "") if job["state"] == "running" else ""
    return f"[{'#' * n}{'.' * (width - n)}] {100 * f:5.1f}% {job['state']:<9} {stage}".rstrip()


def _project_fields(chunk: str | None, frame: int | None) -> dict | None:
    """The form fields choosing a .psz's chunk and frame (None: the defaults)."""
    fields = {**({"chunk": chunk} if chunk else {}), **({"frame": str(frame)} if frame is not None else {})}
    return fields or None
