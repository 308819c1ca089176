// Change over time: the site's steps between consecutive surveys (births, deaths, net change) and one pair's
// transitions (#/sites/{id}/changes/{from}/{to}). The page's helpers come in `ctx` (app.js), as reef3d.js gets them.
import { el, clear, fmt, unitOf } from "/static/ui.js";

const TYPES = ["same", "grow", "shrink", "born", "dead", "fission", "fusion"];
const byType = (kinds) => TYPES.filter((t) => kinds[t]).map((t) => `${kinds[t]} ${t}`)
  .concat(Object.keys(kinds).filter((t) => !TYPES.includes(t)).map((t) => `${kinds[t]} ${t}`)).join(", ");
const signed = (v, digits = 3) => (v == null ? "" : `${v > 0 ? "+" : ""}${fmt(v, digits)}`);
const withUnit = (v, units, power, digits = 3) => (v == null ? "n/a" : `${signed(v, digits)} ${unitOf(units, power)}`);

// Submit a compare job of the pair (on the later survey, naming the earlier) and go to its job page.
async function submitCompare(ctx, from, to, out) {
  try {
    const j = await ctx.api(`/surveys/${to}/jobs`, { method: "POST", body: { kind: "compare", params: { from_survey: from } } });
    location.hash = `#/jobs/${j.id}`;
  } catch (e) { ctx.showError(out, e); }
}

// The inventory's `changes` steps as a table, one row per consecutive pair. `names`: survey id -> "name (date)".
export function changeSteps(ctx, siteId, steps, names) {
  const head = ["From → to", "Births", "Deaths", "Transitions", "Net colonies", "Net planar area", "Net surface area", ""];
  const rows = steps.map((s) => {
    const out = el("div");
    const pair = `${names[s.from_survey] ?? s.from_survey} → ${names[s.to_survey] ?? s.to_survey}`;
    const action = el("td", {});
    if (s.compared) {
      action.append(el("a", { href: `#/sites/${siteId}/changes/${s.from_survey}/${s.to_survey}` }, "Changes of this pair"),
        el("div", { class: "muted" }, "compare job ", el("a", { href: `#/jobs/${s.compare_job_id}` }, `#${s.compare_job_id}`)));
    } else {
      const btn = ctx.writeOnly(el("button", { type: "button", class: "secondary" }, "Compare"));
      btn.addEventListener("click", () => { btn.disabled = true; submitCompare(ctx, s.from_survey, s.to_survey, out).finally(() => { btn.disabled = !ctx.canWrite(); }); });
      action.append(btn);
    }
    const notes = s.notes.map((n) => el("div", { class: n.startsWith("not compared") ? "notcompared" : "muted" }, n));
    action.append(...notes, out);
    const num = (v) => el("td", { class: "num" }, v);
    return el("tr", { "data-from": s.from_survey, "data-to": s.to_survey },
      el("td", {}, pair),
      num(s.compared ? String(s.births) : "not compared"), num(s.compared ? String(s.deaths) : "not compared"),
      el("td", {}, s.compared ? byType(s.transitions || {}) || "none" : "not compared"),
      num(signed(s.count_change, 6) || "0"),
      num(withUnit(s.planar_area_change, s.units, 2)), num(withUnit(s.surface_area_change, s.units, 2)), action);
  });
  return el("table", { "data-testid": "change-steps" }, el("thead", {}, el("tr", {}, ...head.map((h, k) => el("th", { class: [1, 2, 4, 5, 6].includes(k) ? "num" : "" }, h)))),
    el("tbody", {}, ...rows));
}

const colonyLinks = (ids) => (ids.length ? ids.flatMap((id, k) => [k ? ", " : "", el("a", { href: `#/colonies/${id}` }, `#${id}`)]) : ["—"]);

// One pair's transitions, counts and registration (GET /sites/{id}/changes?from=&to=).
export async function changesPage(ctx, main, siteId, from, to) {
  const [site, a, b] = await Promise.all([ctx.api(`/sites/${siteId}`), ctx.api(`/surveys/${from}`), ctx.api(`/surveys/${to}`)]);
  main.append(el("p", {}, el("a", { href: `#/sites/${siteId}` }, `← ${site.name}`)),
    el("h1", {}, `Changes: ${a.name} (${a.date}) → ${b.name} (${b.date})`));
  let c;
  try { c = await ctx.api(`/sites/${siteId}/changes`, { query: { from, to } }); } catch (e) {
    const out = el("div");
    main.append(out); ctx.showError(out, e);
    if (e.status === 404) {
      const btn = ctx.writeOnly(el("button", { type: "button" }, "Compare"));
      btn.addEventListener("click", () => submitCompare(ctx, from, to, out));
      main.append(el("p", {}, btn));
    }
    return;
  }
  const u = c.units;
  main.append(el("p", { class: "muted" }, `compare job `, el("a", { href: `#/jobs/${c.job_id}` }, `#${c.job_id}`),
    ` (method ${c.method}) of result jobs `, el("a", { href: `#/jobs/${c.from_job}` }, `#${c.from_job}`), " → ",
    el("a", { href: `#/jobs/${c.to_job}` }, `#${c.to_job}`), `; areas are 3D surface areas in ${unitOf(u, 2)}`,
    u === "model" ? " (the earlier survey's scale is unknown)" : "", c.current ? "" : "; not the surveys' current results"));
  for (const w of c.warnings) main.append(el("p", { class: "error", role: "alert" }, "⚠ ", w));

  main.append(el("h2", {}, "Transitions by type"));
  main.append(el("table", { class: "kv", "data-testid": "change-counts" }, el("tbody", {},
    ...[...TYPES.filter((t) => t in c.counts), ...Object.keys(c.counts).filter((t) => !TYPES.includes(t))]
      .map((t) => el("tr", {}, el("th", {}, t), el("td", { class: "num" }, String(c.counts[t])))))));

  const r = c.registration;
  // residuals are millimetres-small: in mm when the scale is known
  const len = (v) => (v == null ? "" : u === "m" ? `${fmt(v * 1000, 3)} mm` : `${fmt(v, 3)} ${unitOf(u, 1)}`);
  main.append(el("h2", {}, "Registration (later survey onto the earlier)"));
  main.append(el("table", { class: "kv", "data-testid": "registration" }, el("tbody", {},
    ...[["method", r.method ?? "unknown"], ["why", r.note], ["substrate residual RMS", len(r.residual_rms)],
      ["substrate residual median", len(r.residual_median)], ["substrate residual 90th percentile", len(r.residual_p90)],
      ["scale (later → earlier)", r.scale == null ? "" : fmt(r.scale, 5)], ["shared markers RMS", len(r.marker_rms)],
      ["markers dropped", r.markers_dropped?.length ? r.markers_dropped.join(", ") : r.markers_dropped ? "none" : ""]]
      .filter(([, v]) => v !== undefined && v !== null && v !== "")
      .map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", { class: "num" }, v))))));

  main.append(el("h2", {}, `Transitions (${c.transitions.length})`));
  const filter = el("select", { "aria-label": "transition type" }, el("option", { value: "" }, "all types"),
    ...TYPES.filter((t) => c.counts[t]).map((t) => el("option", { value: t }, t)));
  const body = el("tbody");
  const area = `(${unitOf(u, 2)})`;
  const fill = () => {
    clear(body);
    body.append(...c.transitions.filter((t) => !filter.value || t.type === filter.value).map((t) => el("tr", {},
      el("td", {}, t.type), el("td", {}, t.class_name), el("td", {}, ...colonyLinks(t.colonies_a)), el("td", {}, ...colonyLinks(t.colonies_b)),
      el("td", { class: "num" }, fmt(t.area_a, 3)), el("td", { class: "num" }, fmt(t.area_b, 3)), el("td", { class: "num" }, signed(t.area_change) || "0"))));
  };
  filter.addEventListener("change", fill);
  fill();
  main.append(el("p", {}, el("label", {}, "Show ", filter)));
  main.append(el("table", { "data-testid": "transitions" }, el("thead", {}, el("tr", {},
    ...["Type", "Class", `Colonies in ${a.name}`, `Colonies in ${b.name}`].map((h) => el("th", {}, h)),
    ...[`Area before ${area}`, `Area after ${area}`, `Area change ${area}`].map((h) => el("th", { class: "num" }, h)))), body));
}
