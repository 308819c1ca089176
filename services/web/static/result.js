// A job's result (#/results/ID, also #/reports/ID): first what the survey holds (colonies and areas by class with
// units, views per colony, the scale, warnings to check), then, only where there was something to score against,
// how well it scored and on what (rendered from report.json, every row labelled with its scope).
import { el, fmt, pct, unitOf, table } from "/static/ui.js";

// Which colonies a report row scores and on which images, in words (the same wording as `reeflift demo`).
export function rowScope(row) {
  const n = row.n_eval_images;
  const scored = row.split === "test" ? `scored on the ${n} test images` : `scored on ${n} images${row.in_sample ? " (in-sample)" : ""}`;
  if (String(row.lift_scope || "").startsWith("none")) return `reference: the true colonies, ${scored}`;
  if (row.lift_scope === "all") return `whole survey: all ${row.n_lifted_images} images' detections lifted (the inventory's colonies), ${scored}`;
  return `test split: only the ${row.n_lifted_images} test images' detections lifted, ${scored}`;
}

const methodText = (row) => `${row.method}${row.tau_merge == null ? "" : ` (tau_merge ${row.tau_merge})`}`;

function holds(ctx, res) {
  const u = res.units;
  const out = [];
  out.push(el("p", { class: "lead", "data-testid": "result-total" },
    el("strong", {}, `${res.n_colonies} colonies`), ` · planar area ${fmt(res.planar_area)} ${unitOf(u, 2)} · surface area ${fmt(res.surface_area)} ${unitOf(u, 2)}`));
  out.push(el("p", {}, "Scale: ", res.scale, "."));
  const how = [`method ${res.method ?? "?"}`, res.detections ? `detections “${res.detections}”` : "", res.tau_merge == null ? "" : `tau_merge ${res.tau_merge}`].filter(Boolean);
  out.push(el("p", { class: "muted" }, `${res.kind} job, ${how.join(", ")}`, res.current ? " · the survey's current result (the inventory counts it)" : " · not the survey's current result"));
  if (res.warnings.length) out.push(el("ul", { class: "warnings", "data-testid": "result-warnings" }, ...res.warnings.map((w) => el("li", {}, w))));
  if (!res.n_colonies) { out.push(el("p", { class: "muted" }, "This job stored no colonies.")); return out; }
  out.push(el("h2", {}, "Colonies by class"));
  out.push(table(["Class", "Colonies", `Planar area (${unitOf(u, 2)})`, `Surface area (${unitOf(u, 2)})`, "Median views"],
    [...res.classes.map((c) => [el("a", { href: `#/colonies?survey_id=${res.survey_id}&job_id=${res.job_id}&class_name=${encodeURIComponent(c.class_name)}` }, c.class_name),
      c.count, fmt(c.planar_area), fmt(c.surface_area), c.median_views == null ? "" : fmt(c.median_views)]),
    [el("strong", {}, "all classes"), res.n_colonies, fmt(res.planar_area), fmt(res.surface_area), ""]], { num: [1, 2, 3, 4], testid: "result-classes" }));
  const views = Object.entries(res.views);
  if (views.length) {
    out.push(el("h2", {}, "Views per colony"), el("p", { class: "muted" }, "How many images each colony was detected in: one view means its class and extent rest on one detection."));
    out.push(table(["Images", "Colonies"], views.map(([n, k]) => [n, k]), { num: [0, 1], cls: "narrow" }));
  }
  const link = (id) => el("a", { href: `#/colonies/${id}` }, `#${id}`);
  if (res.n_few_views) {
    out.push(el("h2", {}, `Seen in one image only (${res.n_few_views})`),
      el("p", {}, ...res.few_views.flatMap((c, i) => [i ? ", " : "", link(c.id), ` ${c.class_name}`]), res.n_few_views > res.few_views.length ? " …" : ""));
  }
  if (res.n_overlaps) {
    out.push(el("h2", {}, `Same-class colonies that overlap (${res.n_overlaps})`));
    out.push(table(["Colonies", "Class", "Overlap (of the smaller box)"], res.overlaps.map((o) => [el("span", {}, link(o.a), " and ", link(o.b)), o.class_name, `${Math.round(100 * o.overlap)} %`]), { num: [2], cls: "narrow" }));
  }
  return out;
}

async function scoring(ctx, jobId) {
  const r = await ctx.api(`/reports/${jobId}`);
  const rep = r.report || {};
  const rows = rep.rows || [];
  const out = [el("h2", { id: "scoring" }, "How well it scored"),
    el("p", { class: "muted" }, "Against the survey's annotations (and its truth, for synthetic surveys): the thesis protocol projects the 3D boxes into the test images and takes 11-point AP at IoU 0.25; true 3D AP compares with the true colony boxes. AP in %.")];
  if (rep.in_sample) out.push(el("p", { class: "error" }, "In-sample: the survey had no test split, so every image was scored, including those a detector may have trained on."));
  if (!rows.length) { out.push(el("p", { class: "muted" }, "The report holds no scored rows.")); return out; }
  const cell = (v) => (v == null ? "–" : pct(v));
  out.push(table(["Scope", "Detections", "Method", "mAP 2D", "mAP 3D", "mAP 3D occlusion-aware", "AP3D@0.25", "AP3D@0.5", "Colonies found / true"],
    rows.map((x) => [rowScope(x), x.detections, methodText(x), cell(x.map_2d), cell(x.map_3d), cell(x.map_3d_occl), cell(x.ap3d_iou25), cell(x.ap3d_iou50),
      x.n_pred == null ? "–" : `${x.n_pred} / ${x.n_true}`]), { num: [3, 4, 5, 6, 7, 8], testid: "report-rows" }));
  const perClass = rows.filter((x) => x.ap_3d && Object.keys(x.ap_3d).length);
  if (perClass.length) {
    const classes = Object.keys(perClass[0].ap_3d);
    out.push(el("h3", {}, "AP 3D per class"));
    out.push(table(["Class", ...perClass.map((x) => `${x.method}: ${rowScope(x).split(":")[0]}`)],
      classes.map((c) => [c, ...perClass.map((x) => cell(x.ap_3d[c]))]), { num: perClass.map((_, i) => i + 1) }));
  }
  if (r.plots?.length) {
    out.push(el("h3", {}, "Plots"));
    for (const name of r.plots) {
      const img = el("img", { alt: `plot ${name}` });
      out.push(el("figure", { class: "plot" }, img, el("figcaption", { class: "muted" }, name)));
      ctx.blobUrl(`/reports/${jobId}/plots/${encodeURIComponent(name)}`).then((u) => { img.src = u; }).catch(() => { img.alt += " (not available)"; });
    }
  }
  return out;
}

export async function resultPage(ctx, main, jobId) {
  const [job, res] = await Promise.all([ctx.api(`/jobs/${jobId}`), ctx.api(`/jobs/${jobId}/result`)]);
  main.append(el("p", {}, el("a", { href: `#/jobs/${jobId}` }, "← job"), " · ", el("a", { href: `#/surveys/${res.survey_id}` }, `survey ${res.survey_name}`),
    " · ", el("a", { href: `#/colonies?survey_id=${res.survey_id}&job_id=${jobId}` }, "its colonies"), " · ", el("a", { href: `#/surveys/${res.survey_id}/3d` }, "the reef in 3D")),
  el("h1", {}, `Result of job #${jobId}`, el("span", { class: "muted" }, ` · ${res.site_name}, ${res.survey_name} (${res.survey_date})`)));
  if (job.state !== "succeeded") main.append(el("p", { class: "error" }, `The job is ${job.state}: its result is not complete.`));
  main.append(el("h2", {}, "What the survey holds"), ...holds(ctx, res));
  if (res.has_report) main.append(...(await scoring(ctx, jobId)));
  else if (job.kind === "pipeline") {
    main.append(el("h2", {}, "Scoring"), el("p", { class: "muted" }, "Not scored: the survey has no annotations (COCO boxes) with a test split, so there is nothing to score against. The figures above are what the job found."));
  }
}
