// reeflift's web page: a hash-routed single page over the API (/api/v1, Authorization: Bearer <key>).
// Every request goes through `api()`; nothing here talks to any other origin.
import { el, clear, fmt, degrees, unitOf, chart, scaleSentence, allPages } from "/static/ui.js";
import { changeSteps, changesPage } from "/static/change.js";
import { colonyCrops } from "/static/crops.js";
import { reviewPage } from "/static/review.js";
import { resultPage } from "/static/result.js";
import { jobForm } from "/static/jobform.js";

const API = "/api/v1";
const KEY = "reeflift.key";
const main = document.getElementById("main");
let me = null;

export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : JSON.stringify(detail));
    this.status = status; this.detail = detail;
  }
}

export async function api(path, { method = "GET", body, as = "json", query } = {}) {
  const key = sessionStorage.getItem(KEY);
  const headers = key ? { Authorization: `Bearer ${key}` } : {};
  if (body !== undefined && !(body instanceof FormData)) headers["Content-Type"] = "application/json";
  let url = API + path;
  if (query) {
    const q = new URLSearchParams(Object.entries(query).filter(([, v]) => v !== undefined && v !== null && v !== ""));
    if ([...q].length) url += "?" + q;
  }
  const r = await fetch(url, { method, headers, body: body instanceof FormData ? body : body === undefined ? undefined : JSON.stringify(body) });
  if (r.status === 401 && path !== "/me") { sessionStorage.removeItem(KEY); location.hash = "#/signin"; }
  if (!r.ok) {
    let detail = r.statusText;
    try { const j = await r.json(); detail = j.detail ?? j; } catch { /* not JSON */ }
    throw new ApiError(r.status, detail);
  }
  if (as === "json") return r.status === 204 ? null : r.json();
  if (as === "blob") return r.blob();
  if (as === "text") return r.text();
  return r.arrayBuffer();
}

// An upload with a progress bar (fetch cannot report upload progress).
function upload(method, path, form, bar) {
  return new Promise((resolve, reject) => {
    const x = new XMLHttpRequest();
    x.open(method, API + path);
    x.setRequestHeader("Authorization", `Bearer ${sessionStorage.getItem(KEY)}`);
    x.upload.onprogress = (e) => { if (e.lengthComputable) { bar.max = e.total; bar.value = e.loaded; } };
    x.onload = () => {
      let body = x.responseText;
      try { body = JSON.parse(body); } catch { /* text */ }
      if (x.status >= 200 && x.status < 300) resolve(body); else reject(new ApiError(x.status, body.detail ?? body));
    };
    x.onerror = () => reject(new ApiError(0, "the connection failed"));
    x.send(form);
  });
}

const errorText = (e) => (e instanceof ApiError ? `${e.status}: ${e.message}` : String(e));
const showError = (node, e) => { clear(node); node.append(el("p", { class: "error", role: "alert" }, errorText(e))); };
const canWrite = () => me && me.can_write;
const writeOnly = (node) => { if (!canWrite()) { node.disabled = true; node.title = "needs a write key"; } return node; };

// Objects behind the key (images, downloads) become blob: URLs, so no request goes out without the header.
async function blobUrl(path, query) { return URL.createObjectURL(await api(path, { as: "blob", query })); }
const ctx = { api, showError, canWrite, writeOnly, blobUrl };
async function download(path, query, filename) {
  const a = el("a", { href: await blobUrl(path, query), download: filename });
  document.body.append(a); a.click(); a.remove();
}
// A button that downloads `path` (errors from the API shown in `out`, never swallowed).
function downloadButton(label, path, filename, out, query) {
  const btn = el("button", { type: "button", class: "secondary" }, label);
  btn.addEventListener("click", async () => {
    btn.disabled = true; clear(out); out.append(el("span", { class: "muted" }, `preparing ${filename}…`));
    try { await download(path, typeof query === "function" ? query() : query, filename); clear(out); out.append(el("span", { class: "ok" }, `downloaded ${filename}`)); } catch (e) { showError(out, e); } finally { btn.disabled = false; }
  });
  return btn;
}
// A TagLab project download: TagLab needs the ground size of a pixel (map_px_to_mm_factor), so it is asked for.
function taglabForm(path, filename, label) {
  const out = el("div", { "aria-live": "polite" });
  const mm = el("input", { type: "number", name: "mm_per_px", step: "any", min: 0, value: 5, size: 6 });
  const images = el("input", { type: "checkbox", name: "images", checked: true });
  const btn = downloadButton(label, path, filename, out, () => ({ mm_per_px: mm.value.trim(), images: images.checked }));
  return el("div", { class: "taglab" }, el("form", { class: "inline", onsubmit: (e) => { e.preventDefault(); btn.click(); } },
    el("label", {}, "Pixel size (mm per px)", mm), el("label", { class: "check" }, images, "colour the maps from the survey images (slower)"), btn), out);
}
const SURVEY_FIELDS = [["name", "text", "Name"], ["date", "date", "Date"], ["plot", "text", "Plot (transect, quadrat)"],
  ["metres_per_unit", "number", "Metres per mesh unit (blank: unknown)"]];

// ------------------------------------------------------------------------------------------- router
const routes = [
  [/^#\/signin$/, signIn],
  [/^#\/?$/, sites],
  [/^#\/sites\/(\d+)$/, site],
  [/^#\/sites\/(\d+)\/changes\/(\d+)\/(\d+)$/, (siteId, from, to) => changesPage(ctx, main, siteId, from, to)],
  [/^#\/surveys\/(\d+)$/, survey],
  [/^#\/surveys\/(\d+)\/3d$/, reef3d],
  [/^#\/surveys\/(\d+)\/review$/, async (id, query) => { stopPage = await reviewPage(ctx, main, id, query); }],
  [/^#\/jobs$/, jobs],
  [/^#\/jobs\/(\d+)$/, job],
  [/^#\/results\/(\d+)$/, (id) => resultPage(ctx, main, id)],
  [/^#\/reports\/(\d+)$/, (id) => resultPage(ctx, main, id)],  // the scoring is part of the result page
  [/^#\/colonies$/, colonies],
  [/^#\/colonies\/(\d+)$/, colony],
];
let stopPage = () => {};

async function render() {
  stopPage(); stopPage = () => {};
  const [hash, qs] = (location.hash || "#/").split("?");
  const query = Object.fromEntries(new URLSearchParams(qs || ""));
  if (!sessionStorage.getItem(KEY) && hash !== "#/signin") { location.replace("#/signin"); return; }
  if (sessionStorage.getItem(KEY) && !me) {
    try { me = await api("/me"); } catch (e) { sessionStorage.removeItem(KEY); me = null; location.replace("#/signin"); return; }
  }
  document.getElementById("who").textContent = me ? `${me.lab} · ${me.role} key` : "";
  document.getElementById("signout").hidden = !me;
  clear(main);
  for (const [re, page] of routes) {
    const m = hash.match(re);
    if (m) {
      try { await page(...m.slice(1), query); } catch (e) { showError(main, e); }
      wrapTables(main);
      main.focus({ preventScroll: true });
      return;
    }
  }
  main.append(el("h1", {}, "Not found"), el("p", {}, el("a", { href: "#/" }, "Back to the sites")));
}
// A table wider than the window scrolls inside its own box: the page itself never gets wider than the window.
function wrapTables(root) {
  for (const t of root.querySelectorAll("table")) {
    if (t.parentElement.classList.contains("table-wrap")) continue;
    const box = el("div", { class: "table-wrap" });
    t.replaceWith(box); box.append(t);
  }
}
window.addEventListener("hashchange", render);
document.getElementById("signout").addEventListener("click", () => { sessionStorage.removeItem(KEY); me = null; location.hash = "#/signin"; });

// ------------------------------------------------------------------------------------------- pages
async function signIn() {
  const out = el("div");
  const input = el("input", { type: "password", name: "key", autocomplete: "off", required: true, size: 48, "aria-label": "API key" });
  const form = el("form", { class: "inline" }, el("label", {}, "API key", input), el("button", { type: "submit" }, "Sign in"));
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    sessionStorage.setItem(KEY, input.value.trim());
    try { me = await api("/me"); location.hash = "#/"; } catch (e) { sessionStorage.removeItem(KEY); me = null; showError(out, e); }
  });
  main.append(el("h1", {}, "Sign in"),
    el("p", { class: "muted" }, "Paste an API key (", el("code", {}, "reeflift keys create --lab NAME --role write"),
      "). It is kept in this tab's session storage only."), form, out);
  input.focus();
}

function fieldForm(fields, values, submitLabel, onSubmit) {
  const inputs = {};
  const out = el("div");
  const form = el("form", { class: "inline" });
  for (const [name, type, label] of fields) {
    inputs[name] = el("input", { name, type, step: type === "number" ? "any" : undefined, value: values?.[name] ?? "" });
    form.append(el("label", {}, label, inputs[name]));
  }
  const btn = writeOnly(el("button", { type: "submit" }, submitLabel));
  form.append(btn, out);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const body = {};
    for (const [name, type] of fields) {
      const v = inputs[name].value.trim();
      if (v === "" && values === undefined) continue;
      body[name] = v === "" ? null : type === "number" ? Number(v) : v;
    }
    try { await onSubmit(body); clear(out); } catch (e) { showError(out, e); }
  });
  return form;
}

async function sites() {
  const rows = await allPages(api, "/sites");
  main.append(el("h1", {}, "Sites"));
  main.append(el("table", {}, el("thead", {}, el("tr", {}, ...["Site", "Region", "Latitude (°)", "Longitude (°)"].map((h) => el("th", {}, h)))),
    el("tbody", {}, ...rows.map((s) => el("tr", {}, el("td", {}, el("a", { href: `#/sites/${s.id}` }, s.name)),
      el("td", {}, s.region ?? ""), el("td", { class: "num" }, degrees(s.latitude)), el("td", { class: "num" }, degrees(s.longitude)))))));
  if (!rows.length) main.append(el("p", { class: "muted" }, "No sites yet."));
  main.append(el("h2", {}, "New site"), fieldForm(
    [["name", "text", "Name"], ["region", "text", "Region"], ["latitude", "number", "Latitude (°)"], ["longitude", "number", "Longitude (°)"]],
    undefined, "Create site", async (body) => { const s = await api("/sites", { method: "POST", body }); location.hash = `#/sites/${s.id}`; }));
}

async function site(id) {
  const [s, surveys, inv] = await Promise.all([api(`/sites/${id}`), allPages(api, `/sites/${id}/surveys`), api(`/sites/${id}/inventory`)]);
  main.append(el("h1", {}, s.name, el("span", { class: "muted" }, s.region ? ` · ${s.region}` : "")));
  main.append(el("details", {}, el("summary", {}, "Edit site"), fieldForm(
    [["name", "text", "Name"], ["region", "text", "Region"], ["latitude", "number", "Latitude (°)"], ["longitude", "number", "Longitude (°)"]],
    s, "Save", async (body) => { await api(`/sites/${id}`, { method: "PATCH", body }); render(); })));
  main.append(el("h2", {}, "Surveys"));
  main.append(el("table", {}, el("thead", {}, el("tr", {}, ...["Survey", "Date", "Plot", "Scale"].map((h) => el("th", {}, h)))),
    el("tbody", {}, ...surveys.map((v) => el("tr", {}, el("td", {}, el("a", { href: `#/surveys/${v.id}` }, v.name)),
      el("td", {}, v.date), el("td", {}, v.plot ?? ""), el("td", {}, scaleText(v)))))));
  main.append(el("h2", {}, "New survey"), fieldForm(SURVEY_FIELDS, undefined, "Create survey", async (body) => { const v = await api(`/sites/${id}/surveys`, { method: "POST", body }); location.hash = `#/surveys/${v.id}`; }));
  main.append(el("h2", {}, "Inventory over time"));
  const items = inv.surveys || [];
  if (!items.length || items.every((x) => !x.count)) { main.append(el("p", { class: "muted" }, "No colonies yet.")); return; }
  const unit = inv.units || items[0]?.units || "";
  main.append(chart(items.map((x) => ({ label: `${x.name} (${x.date})`, value: x.count })), "colonies"));
  const classes = [...new Set(items.flatMap((x) => x.classes.map((c) => c.class_name)))].sort();
  main.append(el("table", {}, el("thead", {}, el("tr", {}, el("th", {}, "Class"), ...items.map((x) => el("th", { class: "num" }, `${x.name}: count / planar area${unit ? ` (${unitOf(unit, 2)})` : ""}`)))),
    el("tbody", {}, ...classes.map((c) => el("tr", {}, el("td", {}, c), ...items.map((x) => {
      const t = x.classes.find((k) => k.class_name === c);
      return el("td", { class: "num" }, t ? `${t.count} / ${fmt(t.planar_area, 3)}` : "0");
    }))))));
  if (inv.changes?.length) {
    const names = Object.fromEntries(items.map((x) => [x.survey_id, `${x.name} (${x.date})`]));
    main.append(el("h2", {}, "Change between consecutive surveys"),
      el("p", { class: "muted" }, "Births and deaths come from a compare job of the pair; net changes are the differences of the totals above."),
      changeSteps(ctx, id, inv.changes, names));
  }
  main.append(el("h2", {}, "Export"),
    taglabForm(`/sites/${id}/exports/taglab`, `site-${id}-taglab.zip`, "Download TagLab project (all surveys)"));
}

const scaleText = (v) => (v.metres_per_unit ? `${fmt(v.metres_per_unit)} m per mesh unit` : "unknown (figures in model units)");

const UPLOADS = [
  { kind: "mesh", label: "Mesh (PLY/OBJ/OFF, + labels sidecar)", method: "PUT", path: "mesh", multiple: true },
  { kind: "cameras", label: "Cameras (Metashape XML, COLMAP zip, JSON)", method: "PUT", path: "cameras" },
  { kind: "images", label: "Images (JPEG/PNG, or a zip)", method: "POST", path: "images", multiple: true },
  { kind: "annotations", label: "Annotations (COCO JSON)", method: "PUT", path: "annotations" },
  { kind: "split", label: "Split (split.json)", method: "PUT", path: "split" },
  { kind: "detections", label: "Detections (COCO results; set name asked)", method: "POST", path: "detections" },
];

function uploadForm(u, files) {
  const form = new FormData();
  if (u.kind === "mesh") {
    const labels = files.find((f) => /\.(npy|txt|csv)$/i.test(f.name));
    const mesh = files.find((f) => f !== labels);
    form.append("file", mesh, mesh.name);
    if (labels) form.append("labels", labels, labels.name);
  } else if (u.kind === "images") {
    if (files.length === 1 && /\.(zip|tar|tgz|tar\.gz)$/i.test(files[0].name)) form.append("archive", files[0], files[0].name);
    else for (const f of files) form.append("files", f, f.name);
  } else form.append("file", files[0], files[0].name);
  return form;
}

function dropZone(surveyId, u, onDone) {
  const input = el("input", { type: "file", multiple: u.multiple ? true : undefined, "aria-label": u.label });
  const status = el("div");
  const zone = el("label", { class: "drop", "data-kind": u.kind }, el("strong", {}, u.label), el("div", { class: "muted" }, "drop files here or press to choose"), input, status);
  const send = async (files) => {
    if (!files.length) return;
    let path = `/surveys/${surveyId}/${u.path}`;
    if (u.kind === "detections") {
      const name = prompt("Name of this detection set", files[0].name.replace(/\.json$/i, "").replace(/[^A-Za-z0-9._-]/g, "_"));
      if (!name) return;
      path += `?name=${encodeURIComponent(name)}`;
    }
    const bar = el("progress", { max: 1, value: 0 });
    clear(status); status.append(el("div", {}, files.map((f) => f.name).join(", ")), bar);
    try {
      const r = await upload(u.method, path, uploadForm(u, files), bar);
      status.append(el("div", { class: "ok" }, "stored"), ...(r.warnings || []).map((w) => el("div", { class: "muted" }, w)));
      onDone();
    } catch (e) { status.append(el("div", { class: "error", role: "alert" }, errorText(e))); }
  };
  if (!canWrite()) { input.disabled = true; zone.title = "needs a write key"; }
  input.addEventListener("change", () => send([...input.files]));
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => { e.preventDefault(); zone.classList.remove("over"); if (canWrite()) send([...e.dataTransfer.files]); });
  return zone;
}

// What "What is uploaded" calls each stored file kind (the API's FILE_KINDS).
const FILE_LABELS = {
  mesh: "Mesh", cameras: "Cameras", images: "Images", annotations: "Annotations (COCO boxes)", split: "Train/test split",
  detections: "Detection sets", detector_checkpoint: "Detector checkpoints", fpointnet_checkpoint: "Frustum PointNet checkpoints",
  truth_face_colony: "Truth: colony of each facet", truth_face_labels: "Truth: class of each facet", truth_colonies: "Truth: colonies",
};
const SINGLE = new Set(["mesh", "cameras", "annotations", "split", "truth_face_colony", "truth_face_labels", "truth_colonies"]);

// "What is uploaded" and "What each job needs", re-read after every upload.
function summaryView(summary) {
  const present = summary.present;
  const rows = [];
  for (const [k, n] of Object.entries(present)) {
    if (k === "labels" || k === "detections") continue;  // said below: facet labels with their source, the sets by name
    if (!n && !["mesh", "cameras", "images"].includes(k)) continue;
    const text = SINGLE.has(k) ? (n ? "uploaded" : "not uploaded") : String(n);
    rows.push(el("tr", {}, el("th", {}, FILE_LABELS[k] ?? k.replace(/_/g, " ")), el("td", { class: n ? "" : "error" }, text)));
  }
  if (summary.n_faces != null) rows.push(el("tr", {}, el("th", {}, "Facets"), el("td", {}, summary.n_faces.toLocaleString("en"))));
  const labels = summary.mesh_has_labels ? (present.labels ? "yes (a labels sidecar file)" : "yes (in the mesh file)") : "no (base and consensus work without; refine1 and refine2 need them)";
  rows.push(el("tr", {}, el("th", {}, "Facet labels"), el("td", {}, labels)));
  rows.push(el("tr", {}, el("th", {}, "Detection sets"), el("td", {}, summary.detection_sets.length ? summary.detection_sets.join(", ") : "none")));
  const needs = el("ul", {}, ...Object.entries(summary.missing).map(([kind, miss]) => el("li", {},
    el("strong", {}, kind), ": ", summary.ready[kind] ? el("span", { class: "ok" }, "ready") : el("span", { class: "error" }, `missing ${miss.join("; ")}`))));
  return [el("h2", {}, "What is uploaded"), el("table", { class: "kv", "data-testid": "uploaded" }, el("tbody", {}, ...rows)),
    el("h2", {}, "What each job needs"), needs, ...(summary.warnings || []).map((w) => el("p", { class: "muted" }, "⚠ ", w))];
}

async function survey(id) {
  const [v, summary, jobList] = await Promise.all([api(`/surveys/${id}`), api(`/surveys/${id}/summary`), allPages(api, "/jobs", { survey_id: id })]);
  main.append(el("p", {}, el("a", { href: `#/sites/${v.site_id}` }, "← site")),
    el("h1", {}, v.name, el("span", { class: "muted" }, ` · ${v.date}`)),
    el("p", {}, "Scale: ", el("strong", { "data-testid": "scale" }, scaleSentence(v.metres_per_unit, v.metres_per_unit_source)), ".",
      v.plot ? ` · Plot: ${v.plot}` : ""));
  main.append(el("details", {}, el("summary", {}, "Edit survey"), fieldForm(SURVEY_FIELDS,
    v, "Save", async (body) => { await api(`/surveys/${id}`, { method: "PATCH", body }); render(); })));
  main.append(el("p", {}, el("a", { href: `#/surveys/${id}/3d` }, "Open the reef in 3D"), " · ",
    el("a", { href: `#/surveys/${id}/review` }, "Review its colonies"), " · ",
    el("a", { href: `#/colonies?survey_id=${id}` }, "Colonies of this survey")));

  const summaryBox = el("div", { "aria-live": "polite" }, ...summaryView(summary));
  main.append(summaryBox);
  const refresh = async () => {
    try { const s = await api(`/surveys/${id}/summary`); clear(summaryBox); summaryBox.append(...summaryView(s)); } catch (e) { showError(summaryBox, e); }
  };

  main.append(el("h2", {}, "Upload"));
  main.append(el("div", { class: "grid" }, ...UPLOADS.map((u) => dropZone(id, u, refresh))));

  const meshOut = el("div", { "aria-live": "polite" });
  main.append(el("h2", {}, "Downloads of the current result"),
    taglabForm(`/surveys/${id}/exports/taglab`, `survey-${id}-taglab.zip`, "Download TagLab project"),
    el("p", {}, downloadButton("Download mesh PLY with colony ids", `/surveys/${id}/exports/mesh.ply`, `survey-${id}-colonies.ply`, meshOut),
      el("span", { class: "muted" }, " face properties colony_id and track_id (-1: none); in the mesh's own units and frame")), meshOut);

  main.append(el("h2", {}, "Run a pipeline job"));
  main.append(await jobForm(ctx, id, summary));
  main.append(el("h2", {}, "Jobs"), jobTable(jobList));
}

function jobTable(list) {
  if (!list.length) return el("p", { class: "muted" }, "No jobs yet.");
  return el("table", {}, el("thead", {}, el("tr", {}, ...["Job", "Kind", "State", "Stage", "Progress", "Created"].map((h) => el("th", {}, h)))),
    el("tbody", {}, ...list.map((j) => el("tr", {}, el("td", {}, el("a", { href: `#/jobs/${j.id}` }, `#${j.id}`)), el("td", {}, j.kind),
      el("td", { class: `state-${j.state}` }, j.state), el("td", {}, j.stage ?? ""), el("td", { class: "num" }, `${Math.round(100 * j.progress)} %`),
      el("td", {}, j.created_at)))));
}

async function jobs() {
  main.append(el("h1", {}, "Jobs"), jobTable(await allPages(api, "/jobs")));
}

async function job(id) {
  const head = el("div"), bar = el("progress", { max: 1, value: 0 }), log = el("pre", { class: "log", "aria-live": "polite" });
  const actions = el("p"), out = el("div");
  main.append(el("h1", {}, `Job #${id}`), head, bar, actions, out, el("h2", {}, "Log"), log);
  let timer = null;
  const refresh = async () => {
    const j = await api(`/jobs/${id}`);
    clear(head); clear(actions);
    head.append(el("p", {}, el("a", { href: `#/surveys/${j.survey_id}` }, `survey ${j.survey_id}`), ` · ${j.kind} · `,
      el("strong", { class: `state-${j.state}`, "data-testid": "job-state" }, j.state), j.stage && j.state === "running" ? ` · ${j.stage}` : "",
      ` · ${Math.round(100 * j.progress)} %`), j.error ? el("p", { class: "error" }, j.error) : "");
    bar.value = j.progress;
    log.textContent = j.log || "";
    const active = j.state === "queued" || j.state === "running";
    const cancel = writeOnly(el("button", { type: "button", class: "secondary" }, "Cancel"));
    cancel.disabled ||= !active;
    cancel.addEventListener("click", async () => { try { await api(`/jobs/${id}/cancel`, { method: "POST" }); refresh(); } catch (e) { showError(out, e); } });
    const retry = writeOnly(el("button", { type: "button", class: "secondary" }, "Retry"));
    retry.disabled ||= !(j.state === "failed" || j.state === "cancelled");
    retry.addEventListener("click", async () => { try { const r = await api(`/jobs/${id}/retry`, { method: "POST" }); location.hash = `#/jobs/${r.id ?? id}`; refresh(); } catch (e) { showError(out, e); } });
    actions.append(cancel, " ", retry);
    if (j.state === "succeeded" && j.has_colonies) {
      actions.append(" ", el("a", { href: `#/results/${id}` }, "Result"), " · ", el("a", { href: `#/colonies?job_id=${id}&survey_id=${j.survey_id}` }, "Colonies"));
    }
    if (j.state === "succeeded" && j.kind === "compare" && j.params?.from_survey) {
      const v = await api(`/surveys/${j.survey_id}`);
      actions.append(" ", el("a", { href: `#/sites/${v.site_id}/changes/${j.params.from_survey}/${j.survey_id}` }, "Changes found"));
    }
    if (active) timer = setTimeout(() => refresh().catch((e) => showError(out, e)), 1000);
  };
  stopPage = () => clearTimeout(timer);
  await refresh();
}

const COLONY_COLUMNS = [
  ["id", "Colony", 0, 0], ["class_name", "Class", 0, 0], ["score", "Score", 0, 0], ["planar_area", "Planar area", 2, 1],
  ["surface_area", "Surface area", 2, 1], ["height", "Height", 1, 1], ["max_diameter", "Max diameter", 1, 1], ["n_views", "Views", 0, 0],
];

async function colonies(query) {
  const filters = ["survey_id", "site_id", "class_name", "job_id", "min_score", "min_planar_area"];
  const sort = query.sort || "id", order = query.order || "asc";
  const page = await api("/colonies", { query: { ...Object.fromEntries(filters.map((f) => [f, query[f]])), sort, order, cursor: query.cursor, limit: 50 } });
  const go = (patch) => { const q = new URLSearchParams({ ...query, ...patch }); for (const [k, v] of [...q]) if (!v) q.delete(k); location.hash = `#/colonies?${q}`; };
  main.append(el("h1", {}, "Colonies"));
  const form = el("form", { class: "inline" }, ...filters.map((f) => el("label", {}, f.replace(/_/g, " "), el("input", { name: f, value: query[f] ?? "", size: 10 }))),
    el("button", { type: "submit" }, "Filter"));
  form.addEventListener("submit", (ev) => { ev.preventDefault(); go({ ...Object.fromEntries(filters.map((f) => [f, form.elements[f].value.trim()])), cursor: "" }); });
  main.append(form);
  const exportsQuery = Object.fromEntries(filters.map((f) => [f, query[f]]));
  const out = el("div");
  const dl = (fmtName, label) => downloadButton(label, `/exports/colonies.${fmtName}`, `colonies.${fmtName}`, out, exportsQuery);
  main.append(el("p", {}, "Download: ", dl("csv", "CSV"), " ", dl("geojson", "GeoJSON"), " ", dl("ply", "PLY")), out);
  const units = page.items[0]?.units;
  const head = el("tr", {}, ...COLONY_COLUMNS.map(([key, label, power]) => {
    const arrow = sort === key ? (order === "asc" ? " ▲" : " ▼") : "";
    const unit = power && units ? ` (${unitOf(units, power)})` : "";
    return el("th", { class: key === "class_name" ? "" : "num", "aria-sort": sort === key ? (order === "asc" ? "ascending" : "descending") : "none" },
      el("button", { type: "button", onclick: () => go({ sort: key, order: sort === key && order === "asc" ? "desc" : "asc", cursor: "" }) }, label + unit + arrow));
  }));
  main.append(el("table", { "data-testid": "colonies" }, el("thead", {}, head), el("tbody", {}, ...page.items.map((c) => el("tr", {},
    ...COLONY_COLUMNS.map(([key, , power, digits]) => el("td", { class: key === "class_name" ? "" : "num" },
      key === "id" ? el("a", { href: `#/colonies/${c.id}` }, `#${c.id}`) : power ? fmt(c[key], 3) : key === "score" ? fmt(c[key], 3) : String(c[key] ?? ""))))))));
  const nav = el("p");
  if (query.cursor) nav.append(el("button", { type: "button", class: "secondary", onclick: () => history.back() }, "← Previous page"), " ");
  if (page.next_cursor) nav.append(el("button", { type: "button", onclick: () => go({ cursor: page.next_cursor }) }, "Next page →"));
  if (!page.items.length) nav.append(el("span", { class: "muted" }, "No colonies match."));
  main.append(nav);
}

async function colony(id) {
  const c = await api(`/colonies/${id}`);
  const u = c.units || "model";
  main.append(el("p", {}, el("a", { href: `#/colonies?survey_id=${c.survey_id}` }, "← colonies"), " · ", el("a", { href: `#/surveys/${c.survey_id}/3d?colony=${c.id}` }, "see it in 3D")),
    el("h1", {}, `Colony #${c.id}: ${c.class_name}`));
  const rows = [["score", c.score, ""], ["surface area", c.surface_area, unitOf(u, 2)], ["planar area", c.planar_area, unitOf(u, 2)],
    ["outline area", c.outline_area, unitOf(u, 2)], ["perimeter", c.perimeter, unitOf(u, 1)], ["height", c.height, unitOf(u, 1)],
    ["max diameter", c.max_diameter, unitOf(u, 1)], ["perpendicular width", c.perpendicular_width, unitOf(u, 1)],
    ["hemi-ellipsoid volume", c.hemi_ellipsoid_volume, unitOf(u, 3)], ["convex hull volume", c.convex_hull_volume, unitOf(u, 3)],
    ["rugosity", c.rugosity, ""], ["views", c.n_views, ""], ["facets", c.n_faces, ""], ["method", c.method, ""], ["job", c.job_id, ""],
    ["track", c.track_id == null ? "none (its survey was not compared with a neighbour)" : String(c.track_id), ""]]
    .filter(([, v]) => v !== undefined && v !== null);
  main.append(el("div", { class: "split" },
    el("table", {}, el("tbody", {}, ...rows.map(([k, v, unit]) => el("tr", {}, el("th", {}, k), el("td", { class: "num" }, typeof v !== "number" ? String(v) : unit ? `${fmt(v)} ${unit}` : fmt(v)))))),
    outlineSvg(c)));
  const facetsOut = el("div", { "aria-live": "polite" });
  main.append(el("p", {}, "Facets (the colony cut out of the survey mesh, mesh units): ",
    downloadButton("PLY", `/colonies/${id}/facets.ply`, `colony-${id}.ply`, facetsOut), " ",
    downloadButton("OBJ", `/colonies/${id}/facets.obj`, `colony-${id}.obj`, facetsOut)), facetsOut);
  main.append(el("h2", {}, `In the images (${c.detections.length} detections)`),
    el("p", { class: "muted" }, "Its outline (its facets the camera sees, projected through it) on each image that sees it; dashed: the detection's box."),
    colonyCrops(api, id));
}

function outlineSvg(c) {
  const rings = c.outline?.coordinates ? (c.outline.type === "MultiPolygon" ? c.outline.coordinates.flat() : c.outline.coordinates)
    : c.footprint ? [c.footprint] : [[[c.xmin, c.ymin], [c.xmax, c.ymin], [c.xmax, c.ymax], [c.xmin, c.ymax]]];
  const pts = rings.flat();
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const s = 220 / Math.max(x1 - x0, y1 - y0, 1e-9);
  const ns = "http://www.w3.org/2000/svg";
  const svg = document.createElementNS(ns, "svg");
  svg.setAttribute("viewBox", "-10 -10 240 240"); svg.setAttribute("width", "240"); svg.setAttribute("role", "img");
  svg.setAttribute("aria-label", c.outline ? "planar outline" : "footprint of the colony's box (no outline stored)");
  const path = document.createElementNS(ns, "path");
  path.setAttribute("d", rings.map((r) => "M" + r.map((p) => `${(p[0] - x0) * s},${(y1 - p[1]) * s}`).join("L") + "Z").join(""));
  path.setAttribute("fill", "rgba(10,110,138,.25)"); path.setAttribute("stroke", "#0a6e8a"); path.setAttribute("fill-rule", "evenodd");
  svg.append(path);
  return el("figure", {}, svg, el("figcaption", { class: "muted" }, c.outline ? "planar outline (top view)" : "box footprint (top view)"));
}

async function reef3d(id, query) {
  const v = await api(`/surveys/${id}`);
  const { showReef, HELP } = await import("/static/reef3d.js");
  const viewer = el("div", { id: "viewer", "data-testid": "viewer" });
  const info = el("div", { class: "overlay", "aria-live": "polite" }, "loading the mesh…");
  viewer.append(info);
  main.append(el("p", {}, el("a", { href: `#/surveys/${id}` }, "← survey")), el("h1", {}, `${v.name}: the reef in 3D`), viewer,
    el("p", { class: "muted", "data-testid": "help3d" }, "Click a colony box to select it. ", HELP));
  const stop = await showReef(viewer, info, { api, surveyId: id, survey: v, selected: query.colony ? Number(query.colony) : null });
  stopPage = stop;
}

render();
