// The review view, #/surveys/{id}/review: the queue of colonies most doubtful first (GET /surveys/{id}/review)
// beside the selected colony's image crops with its outline drawn, its top-view outline (with a cut-line tool for
// split) and the reef in 3D zoomed to it (facet picking for reshape and add). Every change is an edit
// (POST /surveys/{id}/edits) made on the version the reviewer saw; the history lists them with undo.
// Keys: c confirm, x reject, r reclassify, m merge with the chosen neighbour, s split along the cut line,
// u undo the latest edit, a add (draw a box on a crop), j / k next / previous in the queue.
import { el, clear, fmt, unitOf, allPages } from "/static/ui.js";
import { colonyCrops, OUTLINE } from "/static/crops.js";

const SVG = "http://www.w3.org/2000/svg";
const ADD_RGB = [0.2, 1.0, 0.4], REMOVE_RGB = [0.1, 0.1, 0.1];
export const KEYS = [["c", "confirm"], ["x", "reject"], ["r", "reclassify"], ["m", "merge with the neighbour"],
  ["s", "split along the cut line"], ["u", "undo the latest edit"], ["a", "add: draw a box on a crop"], ["j / k", "next / previous"]];

const svgNode = (tag, attrs = {}) => { const n = document.createElementNS(SVG, tag); for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v); return n; };
const rings = (c) => (c.outline?.coordinates ? (c.outline.type === "MultiPolygon" ? c.outline.coordinates.flat() : c.outline.coordinates)
  : c.footprint ? [c.footprint] : [[[c.xmin, c.ymin], [c.xmax, c.ymin], [c.xmax, c.ymax], [c.xmin, c.ymax]]]);
const ref = (c) => ({ id: c.id, version: c.version ?? 1 });
const boxGap = (a, b) => Math.max(0, a.xmin - b.xmax, b.xmin - a.xmax) + Math.max(0, a.ymin - b.ymax, b.ymin - a.ymax) + Math.max(0, a.zmin - b.zmax, b.zmin - a.zmax);

// The top view: the colony's outline, its neighbours' faint, and a polyline the reviewer draws across it
// (click to add a point, double-click or Enter to finish, Escape to clear). Coordinates are the outline's own.
function topView(c, neighbours, onCut) {
  const all = [c, ...neighbours].flatMap((k) => rings(k).flat());
  const own = rings(c).flat();
  const xs = own.map((p) => p[0]), ys = own.map((p) => p[1]);
  const pad = 0.35 * Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys), 1e-6);
  const x0 = Math.min(...xs) - pad, x1 = Math.max(...xs) + pad, y0 = Math.min(...ys) - pad, y1 = Math.max(...ys) + pad;
  const S = 300 / Math.max(x1 - x0, y1 - y0);
  const W = (x1 - x0) * S, H = (y1 - y0) * S;
  const X = (p) => `${(p[0] - x0) * S},${(y1 - p[1]) * S}`;
  // data-*: the mapping from outline coordinates to the SVG's, for scripted reviewers (the browser test)
  const svg = svgNode("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", role: "img", class: "topview",
    "data-x0": x0, "data-y1": y1, "data-scale": S, "data-width": W,
    "aria-label": `top view of colony #${c.id}: click to draw a cut line, double-click or Enter to finish` });
  svg.append(svgNode("rect", { x: 0, y: 0, width: W, height: H, fill: "#0b2530" }));
  for (const n of neighbours) {
    if (!all.length) break;
    svg.append(svgNode("path", { d: rings(n).map((r) => "M" + r.map(X).join("L") + "Z").join(""), fill: "rgba(255,255,255,.08)",
      stroke: "rgba(255,255,255,.5)", "fill-rule": "evenodd", "data-neighbour": n.id }));
  }
  svg.append(svgNode("path", { d: rings(c).map((r) => "M" + r.map(X).join("L") + "Z").join(""), fill: "rgba(255,43,214,.25)",
    stroke: OUTLINE, "stroke-width": 2, "fill-rule": "evenodd", "data-testid": "top-outline" }));
  const line = svgNode("polyline", { fill: "none", stroke: "#f0b400", "stroke-width": 2.5, "stroke-dasharray": "6 3", "data-testid": "cut-line" });
  svg.append(line);
  let cut = [], done = false;
  const draw = () => line.setAttribute("points", cut.map(X).join(" "));
  const at = (e) => { const r = svg.getBoundingClientRect(); return [x0 + ((e.clientX - r.left) / r.width) * W / S, y1 - ((e.clientY - r.top) / r.height) * H / S]; };
  svg.addEventListener("click", (e) => { if (done) { cut = []; done = false; } cut.push(at(e)); draw(); onCut(cut.length >= 2 ? cut : null, false); });
  svg.addEventListener("dblclick", (e) => { e.preventDefault(); done = true; onCut(cut.length >= 2 ? cut : null, true); });
  svg.tabIndex = 0;
  svg.addEventListener("keydown", (e) => {
    if (e.key === "Enter") { done = true; onCut(cut.length >= 2 ? cut : null, true); }
    if (e.key === "Escape") { cut = []; done = false; draw(); onCut(null, false); }
  });
  return svg;
}

function doubtChips(c) {
  return el("span", { class: "doubts" }, ...(c.doubts || []).map((d) => el("span", { class: "doubt", "data-code": d.code, title: d.code }, d.text)));
}

function editLine(e) {
  const ids = (xs) => (xs || []).map((c) => `#${c.id}`).join(", ") || "—";
  return `edit #${e.id} ${e.kind}: ${ids(e.before)} → ${ids(e.after)} · key ${e.key_id} · ${String(e.created_at).replace("T", " ").slice(0, 19)} UTC`;
}

export async function reviewPage(ctx, main, surveyId, query = {}) {
  const { api, showError, canWrite } = ctx;
  const [survey, legend] = await Promise.all([api(`/surveys/${surveyId}`), api(`/surveys/${surveyId}/view/legend`)]);
  const classNames = legend.classes.filter((k) => k.id !== 0).map((k) => k.name);
  const state = { order: query.order || "confidence", status: query.status || "all", queue: [], all: [], current: null,
    detail: null, cut: null, mode: null, add: new Set(), remove: new Set(), history: [], progress: null };
  const msg = el("div", { class: "review-msg", "aria-live": "polite", "data-testid": "review-msg" });
  const progressText = el("strong", { "data-testid": "progress" }, "…");
  const bar = el("progress", { max: 1, value: 0 });
  const orderSel = el("select", { name: "order", "aria-label": "queue order" },
    ...[["confidence", "most doubtful first"], ["largest", "largest first"], ["id", "by id"]].map(([v, t]) => el("option", { value: v, selected: v === state.order }, t)));
  const statusSel = el("select", { name: "status", "aria-label": "which colonies" },
    ...[["all", "all colonies"], ["unreviewed", "unreviewed only"]].map(([v, t]) => el("option", { value: v, selected: v === state.status }, t)));
  const queueList = el("ol", { class: "queue", "data-testid": "queue" });
  const panel = el("div", { class: "review-panel" });
  const historyList = el("ol", { class: "history", "data-testid": "history" });
  const viewer = el("div", { id: "viewer", class: "review-3d", "data-testid": "viewer" });
  const tools = el("div", { class: "actions" });
  const info = el("div", { class: "overlay", "aria-live": "polite" }, "loading the mesh…");
  viewer.append(info);
  main.append(el("p", {}, el("a", { href: `#/surveys/${surveyId}` }, "← survey"), " · ", el("a", { href: `#/colonies?survey_id=${surveyId}` }, "colony table")),
    el("h1", {}, `${survey.name}: review`),
    el("div", { class: "review-head" }, el("span", {}, progressText), bar, el("label", {}, "Order ", orderSel), el("label", {}, "Show ", statusSel)),
    el("p", { class: "muted keys" }, "Keys: ", ...KEYS.flatMap(([k, t], i) => [i ? " · " : "", el("kbd", {}, k), ` ${t}`])),
    msg,
    el("div", { class: "review" }, el("section", { class: "queue-col", "aria-label": "review queue" }, el("h2", {}, "Queue"), queueList),
      el("section", { class: "review-main", "aria-label": "the selected colony" }, panel, viewer, tools)),
    el("h2", {}, "History"), historyList);
  if (!canWrite()) msg.append(el("p", { class: "muted" }, "A read key sees the queue; edits need a write key."));

  const say = (text, cls = "ok") => { clear(msg); msg.append(el("p", { class: cls, role: cls === "error" ? "alert" : undefined }, text)); };
  const fail = (e) => {
    if (e.status === 409 && e.detail && typeof e.detail === "object") {
      const more = e.detail.newer_edit ? ` (edit #${e.detail.newer_edit} changed it: the queue is refreshed)` : e.detail.dependants ? ` (undo edits ${e.detail.dependants.map((d) => `#${d}`).join(", ")} first)` : "";
      say(`409: ${e.detail.detail}${more}`, "error");
    } else showError(msg, e);
  };

  let reef = null;
  // One walk of the survey's colonies serves the queue's first load and the 3D view's boxes; after an edit the
  // view gets the list the queue walked again.
  let firstWalk = allPages(api, "/colonies", { survey_id: surveyId });
  const reefReady = import("/static/reef3d.js").then(({ showReef }) => showReef(viewer, info, {
    api, surveyId, survey, colonies: firstWalk, pickActive: () => state.mode === "reshape",
    onPick: (p) => pickFacets(p), onColony: (c) => { if (c) selectById(c.id); },
  })).then((r) => { reef = r; return r; }).catch((e) => { showError(info, e); });

  async function loadQueue() {
    let progress = null;
    const [queue, all] = await Promise.all([
      allPages(api, `/surveys/${surveyId}/review`, { order: state.order, status: state.status }, (p) => { progress = p.progress; }),
      firstWalk || allPages(api, "/colonies", { survey_id: surveyId }),
    ]);
    firstWalk = null;
    state.queue = queue; state.all = all; state.progress = progress;
    progressText.textContent = `${progress.reviewed} of ${progress.total} reviewed`;
    bar.max = Math.max(1, progress.total); bar.value = progress.reviewed;
    clear(queueList);
    for (const c of queue) {
      const b = el("button", { type: "button", class: "queue-item", "data-colony": c.id, "data-status": c.review_status },
        el("span", {}, `#${c.id} ${c.class_name}`), el("span", { class: "muted" },
          ` · ${fmt(c.planar_area, 3)} ${unitOf(c.units, 2)} · confidence ${c.confidence == null ? "?" : fmt(c.confidence, 2)}${c.review_status && c.review_status !== "unreviewed" ? ` · ${c.review_status}` : ""}${c.origin && c.origin !== "lifted" ? ` · ${c.origin}` : ""}`),
        doubtChips(c));
      b.addEventListener("click", () => select(c));
      queueList.append(el("li", {}, b));
    }
    if (!queue.length) queueList.append(el("li", { class: "muted" }, "Nothing to review."));
    queueList.dataset.count = String(queue.length);
  }

  async function loadHistory() {
    state.history = await allPages(api, `/surveys/${surveyId}/edits`);
    clear(historyList);
    for (const e of state.history) {
      const undo = ctx.writeOnly(el("button", { type: "button", class: "secondary" }, "Undo"));
      undo.disabled ||= !!e.undone_at;
      undo.addEventListener("click", () => undoEdit(e.id));
      const open = (cs) => (cs || []).map((k) => el("button", { type: "button", class: "link", "data-open": k.id, onclick: () => selectById(k.id) }, `#${k.id}`));
      historyList.append(el("li", { class: e.undone_at ? "undone" : "", "data-edit": e.id, "data-kind": e.kind },
        el("span", {}, editLine(e)), " · open ", ...open(e.before), " → ", ...open(e.after), e.undone_at ? el("span", { class: "muted" }, ` · undone ${String(e.undone_at).slice(0, 19).replace("T", " ")}`) : "", " ", undo));
    }
    if (!state.history.length) historyList.append(el("li", { class: "muted" }, "No edits yet."));
  }

  // A colony out of the reviewed result (rejected, merged away) opens too: its crops are where a box adds it back.
  const selectById = (id) => select(state.queue.find((k) => k.id === id) || state.all.find((k) => k.id === id) || { id });

  async function select(c) {
    state.current = c; state.cut = null; state.mode = null; state.add.clear(); state.remove.clear();
    for (const b of queueList.querySelectorAll("button.queue-item")) b.setAttribute("aria-current", String(Number(b.dataset.colony) === c.id));
    const detail = await api(`/colonies/${c.id}`);
    if (state.current !== c) return;
    state.detail = { ...c, ...detail };
    renderPanel();
    const r = await reefReady;
    if (r && state.current === c) { r.highlightFaces([], ADD_RGB, "add"); r.highlightFaces([], REMOVE_RGB, "remove"); r.focus(state.detail); }
  }

  const neighbours = (c) => state.all.filter((k) => k.id !== c.id)
    .map((k) => [k, boxGap(c, k)]).filter(([, g]) => g <= 0.25 * Math.max(c.max_diameter || 0, c.xmax - c.xmin, c.ymax - c.ymin))
    .sort((a, b) => a[1] - b[1] || a[0].id - b[0].id).map(([k]) => k);

  function renderPanel() {
    const c = state.detail;
    clear(panel);
    const u = c.units || "model";
    const retired = !state.all.some((k) => k.id === c.id);
    const near = neighbours(c);
    const classSel = el("select", { name: "class_name", "aria-label": "class" }, ...classNames.map((n) => el("option", { value: n, selected: n === c.class_name }, n)));
    const mergeSel = el("select", { name: "merge_with", "aria-label": "neighbour to merge with" },
      ...near.map((k) => el("option", { value: k.id }, `#${k.id} ${k.class_name}`)));
    const btn = (label, key, fn, extra = {}) => {
      const b = ctx.writeOnly(el("button", { type: "button", "data-action": key, ...extra }, label, el("kbd", {}, key)));
      b.addEventListener("click", fn); return b;
    };
    const cutBtn = btn("Split along the cut", "s", () => act("split"));
    cutBtn.disabled ||= true;
    const reshapeBtn = ctx.writeOnly(el("button", { type: "button", class: "secondary", "data-action": "reshape", "aria-pressed": "false" }, "Pick facets in 3D"));
    const applyReshape = ctx.writeOnly(el("button", { type: "button", "data-action": "apply-reshape", disabled: true }, "Apply reshape"));
    const addFromFacets = ctx.writeOnly(el("button", { type: "button", class: "secondary", "data-action": "add-faces", disabled: true }, "Add the picked facets as a new colony"));
    const brush = el("input", { type: "number", name: "brush", min: 0, step: "any", value: fmt(0.1 * Math.max(c.max_diameter || 0, 1e-3) / (c.metres_per_unit || 1), 2), size: 6 });
    const pickInfo = el("span", { class: "muted", "data-testid": "pick-info" });
    const updatePick = () => {
      pickInfo.textContent = `${state.add.size} facets to add, ${state.remove.size} to remove`;
      applyReshape.disabled = !canWrite() || !(state.add.size || state.remove.size);
      addFromFacets.disabled = !canWrite() || !state.add.size;
      reef?.highlightFaces([...state.add], ADD_RGB, "add"); reef?.highlightFaces([...state.remove], REMOVE_RGB, "remove");
    };
    state.updatePick = updatePick;
    reshapeBtn.addEventListener("click", () => {
      state.mode = state.mode === "reshape" ? null : "reshape";
      reshapeBtn.setAttribute("aria-pressed", String(state.mode === "reshape"));
      say(state.mode === "reshape" ? "Click the reef to add facets within the brush (Shift+click removes); then Apply." : "Facet picking off.", "muted");
    });
    applyReshape.addEventListener("click", () => act("reshape"));
    addFromFacets.addEventListener("click", () => act("add-faces"));
    state.brush = () => Number(brush.value) || 0;
    const crops = colonyCrops(api, c.id, { limit: 4, boxTool: true, onBox: (b) => { state.box = b; act("add"); } });
    const top = topView(c, near, (cut, finished) => {
      state.cut = cut; cutBtn.disabled = !canWrite() || !cut;
      if (finished && cut) say(`Cut line of ${cut.length} points drawn: press s or "Split along the cut".`, "muted");
    });
    panel.append(
      el("h2", { "data-testid": "current" }, `Colony #${c.id}: ${c.class_name}`, retired ? el("span", { class: "muted" }, " (not in the reviewed result)") : ""),
      el("p", {}, `planar area ${fmt(c.planar_area, 3)} ${unitOf(u, 2)} · ${c.n_views ?? "?"} views · confidence ${c.confidence == null ? "?" : fmt(c.confidence, 2)} · review: ${c.review_status || "unreviewed"}`,
        c.origin && c.origin !== "lifted" ? ` · origin: ${c.origin}` : "", " · ", el("a", { href: `#/colonies/${c.id}` }, "colony page")),
      doubtChips(c),
      el("div", { class: "actions" }, btn("Confirm", "c", () => act("confirm")), btn("Reject", "x", () => act("reject")),
        el("span", { class: "group" }, classSel, btn("Reclassify", "r", () => act("reclassify", { class_name: classSel.value }))),
        el("span", { class: "group" }, mergeSel, (() => { const b = btn("Merge", "m", () => act("merge", { with: Number(mergeSel.value) })); b.disabled ||= !near.length; return b; })()),
        btn("Undo", "u", () => undoLatest(), { class: "secondary" })),
      el("div", { class: "review-views" },
        el("figure", { class: "top" }, top, el("figcaption", { class: "muted" }, `Top view (${unitOf(u, 1)}): click to draw a cut line across it, double-click to finish. `, cutBtn)),
        el("div", { class: "crops-col" }, el("p", { class: "muted" }, "Its outline in the images. To add a missed colony, drag a box on a crop (key a) — class: ", classSel.cloneNode(true)), crops)),
    );
    clear(tools);
    tools.append(reshapeBtn, el("label", {}, "brush radius (mesh units) ", brush), applyReshape, addFromFacets, pickInfo);
    const addClass = panel.querySelector(".crops-col select");
    addClass.name = "add_class"; addClass.setAttribute("aria-label", "class of an added colony");
    state.addClass = () => addClass.value;
    updatePick();
  }

  async function pickFacets({ point, shift }) {
    const c = state.detail;
    if (!c || state.mode !== "reshape") return;
    try {
      const r = await api(`/surveys/${surveyId}/view/pick`, { query: { x: point[0], y: point[1], z: point[2], radius: state.brush() } });
      const own = new Set((await api(`/colonies/${c.id}/faces`)).face_ids);
      for (const f of r.face_ids) {
        if (shift) { if (own.has(f)) { state.remove.add(f); state.add.delete(f); } }
        else if (!own.has(f)) { state.add.add(f); state.remove.delete(f); }
      }
      state.updatePick();
      const info = panel.ownerDocument.querySelector("[data-testid=pick-info]");
      if (info) info.dataset.picks = String(Number(info.dataset.picks || 0) + 1);
    } catch (e) { fail(e); }
  }

  async function act(kind, opts = {}) {
    const c = state.detail;
    if (!c || !canWrite()) return;
    let body;
    if (kind === "confirm" || kind === "reject") body = { kind, colonies: [ref(c)] };
    else if (kind === "reclassify") body = { kind, colonies: [ref(c)], class_name: opts.class_name };
    else if (kind === "merge") {
      const other = state.all.find((k) => k.id === opts.with);
      if (!other) { say("No neighbour to merge with.", "error"); return; }
      body = { kind, colonies: [ref(c), ref(other)] };
    } else if (kind === "split") {
      if (!state.cut) { say("Draw a cut line across the top view first.", "error"); return; }
      body = { kind, colonies: [ref(c)], cut: state.cut };
    } else if (kind === "reshape") body = { kind, colonies: [ref(c)], add_faces: [...state.add], remove_faces: [...state.remove] };
    else if (kind === "add-faces") body = { kind: "add", colonies: [], faces: [...state.add], class_name: state.addClass() };
    else if (kind === "add") body = { kind, colonies: [], box: state.box, class_name: state.addClass() };
    try {
      const e = await api(`/surveys/${surveyId}/edits`, { method: "POST", body });
      say(editLine(e));
      await afterEdit(e, kind);
    } catch (e) { fail(e); if (e.status === 409) await refresh(c.id); }
  }

  async function afterEdit(e, kind) {
    const idx = state.queue.findIndex((k) => k.id === state.current?.id);
    await refresh(null);
    reef?.setColonies(state.all);
    const produced = (e.after || []).find((k) => state.all.some((a) => a.id === k.id));
    if ((kind === "confirm" || kind === "reject" || kind === "reclassify") && state.queue.length) {
      const next = state.queue[Math.min(Math.max(idx + (state.status === "unreviewed" ? 0 : 1), 0), state.queue.length - 1)];
      select(next);
    } else if (produced) selectById(produced.id);
    else if (state.queue.length) select(state.queue[0]);
  }

  async function refresh(keepId) {
    await Promise.all([loadQueue(), loadHistory()]);
    if (keepId) selectById(keepId);
  }

  async function undoEdit(id) {
    try {
      const e = await api(`/edits/${id}/undo`, { method: "POST" });
      say(`undid ${editLine(e)}`);
      await refresh(null);
      reef?.setColonies(state.all);
      const back = (e.before || []).find((k) => state.all.some((a) => a.id === k.id));
      if (back) selectById(back.id); else if (state.queue.length) select(state.queue[0]);
    } catch (e) { fail(e); }
  }
  const undoLatest = () => { const e = state.history.find((k) => !k.undone_at); if (e) undoEdit(e.id); else say("Nothing to undo.", "muted"); };

  const onKey = (ev) => {
    if (ev.ctrlKey || ev.metaKey || ev.altKey || /^(INPUT|SELECT|TEXTAREA)$/.test(ev.target.tagName)) return;
    const k = ev.key.toLowerCase();
    const click = (a) => { const b = panel.querySelector(`button[data-action='${a}']`); if (b && !b.disabled) b.click(); };
    const move = (d) => { const i = state.queue.findIndex((q) => q.id === state.current?.id); const n = state.queue[Math.min(Math.max(i + d, 0), state.queue.length - 1)]; if (n) select(n); };
    if (k === "j") move(1); else if (k === "k") move(-1);
    else if (k === "a") { const f = panel.querySelector(".crop-frame svg"); f?.scrollIntoView({ block: "center" }); say("Drag a box on a crop to add the colony it shows.", "muted"); }
    else if ("cxrmsu".includes(k) && k.length === 1) click(k);
    else return;
    ev.preventDefault();
  };
  document.addEventListener("keydown", onKey);
  orderSel.addEventListener("change", () => { state.order = orderSel.value; refresh(state.current?.id); });
  statusSel.addEventListener("change", () => { state.status = statusSel.value; refresh(state.current?.id); });

  await refresh(null);
  const first = query.colony ? Number(query.colony) : state.queue[0]?.id;
  if (first) selectById(first);
  return () => { document.removeEventListener("keydown", onKey); reef?.(); };
}
