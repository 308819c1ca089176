// The pipeline job form, built from the typed parameters' JSON schema (GET /job-kinds/pipeline/params) and the
// consensus method's (GET /job-kinds/pipeline/consensus-params): one typed field per parameter with its meaning and
// range, and only the fields the chosen method and detection source use.
import { el } from "/static/ui.js";

// Parameters by what uses them: the rest (method, in_sample) always show.
const DETECTOR_ONLY = ["detector", "name", "split", "score_threshold"];  // detect first, then lift
const THESIS_ONLY = ["tau_merge", "overlap"];  // base / refine1 / refine2 merge boxes; consensus does not
const LABELS = {
  detections: "Detection set", detector: "Detector checkpoint (file id)", name: "Name of the set the detector writes",
  split: "Images the detector runs on", score_threshold: "Detector score threshold", method: "Method",
  tau_merge: "Merge threshold (tau_merge)", overlap: "Merge overlap measure", in_sample: "Score every image (in-sample)",
};

function rangeText(p) {
  const lo = p.minimum != null ? `≥ ${p.minimum}` : p.exclusiveMinimum != null ? `> ${p.exclusiveMinimum}` : "";
  const hi = p.maximum != null ? `≤ ${p.maximum}` : "";
  return [lo, hi].filter(Boolean).join(" and ");
}

// One typed field: {node, read() -> value or undefined (left at its default), name}.
function field(name, p, { label, options } = {}) {
  let input;
  if (options) {
    input = el("select", { name }, ...options);
  } else if (p.enum) {
    input = el("select", { name }, ...(p.optional ? [el("option", { value: "" }, "(default)")] : []),
      ...p.enum.map((o) => el("option", { value: o, selected: o === p.default }, o)));
  } else if (p.type === "boolean") {
    input = el("input", { type: "checkbox", name, checked: p.default ? true : undefined });
  } else if (p.type === "number" || p.type === "integer") {
    input = el("input", { type: "number", name, step: p.type === "integer" ? 1 : "any", min: p.minimum ?? p.exclusiveMinimum, max: p.maximum, value: p.default ?? "", size: 8 });
  } else {
    input = el("input", { type: "text", name, value: p.default ?? "" });
  }
  const help = [p.description, rangeText(p) && `range ${rangeText(p)}`, p.default != null && p.type !== "boolean" && !options ? `default ${p.default}` : ""].filter(Boolean).join("; ");
  const node = p.type === "boolean"
    ? el("label", { class: "field check" }, input, el("span", {}, label || p.title || name, help ? el("small", { class: "muted" }, ` (${help})`) : ""))
    : el("label", { class: "field" }, el("span", {}, label || p.title || name), input, help ? el("small", { class: "muted" }, help) : "");
  const read = () => {
    if (p.type === "boolean") return input.checked !== !!p.default ? input.checked : undefined;
    const v = input.value.trim();
    if (v === "" || (!options && String(p.default ?? "") === v)) return undefined;
    return p.type === "number" || p.type === "integer" ? Number(v) : v;
  };
  return { name, node, read, input };
}

export async function jobForm(ctx, surveyId, summary) {
  const [schema, cschema] = await Promise.all([ctx.api("/job-kinds/pipeline/params"), ctx.api("/job-kinds/pipeline/consensus-params")]);
  const defs = schema.$defs || {};
  const resolve = (p) => (p.$ref ? defs[p.$ref.split("/").pop()] : p);
  const plain = (p) => { p = resolve(p); if (p.anyOf) { const t = p.anyOf.find((x) => x.type !== "null"); return { ...p, ...resolve(t || {}), optional: true }; } return p; };
  const form = el("form", { class: "jobform", "data-testid": "job-form" });
  const out = el("div");
  const fields = {};
  for (const [name, raw] of Object.entries(schema.properties || {})) {
    if (name === "consensus") continue;
    const p = plain(raw);
    const opts = name === "detections"
      ? [...summary.detection_sets.map((s) => el("option", { value: s, selected: s === summary.detection_sets[0] }, s)), el("option", { value: "" }, "none: run a detector checkpoint first")]
      : undefined;
    fields[name] = field(name, p, { label: LABELS[name], options: opts });
  }
  const consensus = Object.entries(cschema.properties).map(([name, p]) => field(name, p));
  const consensusBox = el("details", { class: "consensus", "data-testid": "consensus-params" },
    el("summary", {}, "Consensus parameters (defaults suit most surveys)"), el("div", { class: "fields" }, ...consensus.map((f) => f.node)));
  const main = el("div", { class: "fields" }, ...Object.values(fields).map((f) => f.node));
  // Show what the chosen method and detection source use, and nothing else.
  const update = () => {
    const method = fields.method.input.value;
    const detect = fields.detections && !fields.detections.input.value;
    for (const n of DETECTOR_ONLY) if (fields[n]) fields[n].node.hidden = !detect;
    for (const n of THESIS_ONLY) if (fields[n]) fields[n].node.hidden = method === "consensus";
    consensusBox.hidden = method !== "consensus";
  };
  form.addEventListener("change", update);
  update();
  const btn = ctx.writeOnly(el("button", { type: "submit" }, "Submit"));
  form.append(main, consensusBox, el("p", {}, btn), out);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const params = {};
    for (const f of Object.values(fields)) {
      if (f.node.hidden) continue;
      const v = f.read();
      if (v !== undefined) params[f.name] = v;
    }
    if (fields.detections && !fields.detections.input.value) delete params.detections;
    if (!consensusBox.hidden) {
      const c = {};
      for (const f of consensus) { const v = f.read(); if (v !== undefined) c[f.name] = v; }
      if (Object.keys(c).length) params.consensus = c;
    }
    try {
      const j = await ctx.api(`/surveys/${surveyId}/jobs`, { method: "POST", body: { kind: "pipeline", params } });
      location.hash = `#/jobs/${j.id}`;
    } catch (e) { ctx.showError(out, e); }
  });
  return form;
}
