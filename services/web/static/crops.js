// A colony in the survey images: one crop per image that sees it (GET /colonies/{id}/views), with the colony's
// outline drawn on it (its visible facets projected through that image's camera) and its detection's box, if any.
// The review view adds a box tool: drag on a crop to draw a missed colony's box, in the image's own pixels.
import { el } from "/static/ui.js";

const SVG = "http://www.w3.org/2000/svg";
export const OUTLINE = "#ff2bd6";  // the 3D view's highlight colour: the same colony in both

function svgNode(tag, attrs) {
  const n = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v);
  return n;
}

function cropFigure(api, colonyId, v, { boxTool, onBox, size }) {
  const [x0, y0, x1, y1] = v.crop, w = x1 - x0, h = y1 - y0;
  const img = el("img", { alt: `${v.image}: colony #${colonyId}, outline drawn`, width: w, height: h });
  img.style.height = `${Math.round(Math.min(160, (320 * h) / w))}px`;  // small crops enlarged, wide ones kept narrow
  const svg = svgNode("svg", { viewBox: `0 0 ${w} ${h}`, preserveAspectRatio: "none", class: "crop-overlay" });
  if (v.outline.length) {
    svg.append(svgNode("path", { d: v.outline.map((r) => "M" + r.map((p) => `${p[0]},${p[1]}`).join("L") + "Z").join(""),
      fill: "rgba(255,43,214,.12)", stroke: OUTLINE, "stroke-width": Math.max(1.5, w / 180), "fill-rule": "evenodd",
      "vector-effect": "non-scaling-stroke", "data-testid": "crop-outline" }));
  }
  if (v.detection_box) {
    const [a, b, c, d] = v.detection_box;
    svg.append(svgNode("rect", { x: a, y: b, width: c - a, height: d - b, fill: "none", stroke: "#f0b400",
      "stroke-dasharray": "4 3", "vector-effect": "non-scaling-stroke" }));
  }
  const frame = el("div", { class: "crop-frame", "data-image": v.image }, img, svg);
  if (boxTool) {
    frame.classList.add("box-tool");
    let start = null, rect = null;
    const at = (e) => {
      const r = svg.getBoundingClientRect();
      return [Math.min(w, Math.max(0, ((e.clientX - r.left) / r.width) * w)), Math.min(h, Math.max(0, ((e.clientY - r.top) / r.height) * h))];
    };
    svg.addEventListener("pointerdown", (e) => {
      e.preventDefault(); start = at(e); svg.setPointerCapture(e.pointerId);
      rect?.remove(); rect = svgNode("rect", { fill: "rgba(240,180,0,.2)", stroke: "#f0b400", "vector-effect": "non-scaling-stroke", "data-testid": "drawn-box" });
      svg.append(rect);
    });
    svg.addEventListener("pointermove", (e) => {
      if (!start) return;
      const p = at(e);
      rect.setAttribute("x", Math.min(p[0], start[0])); rect.setAttribute("y", Math.min(p[1], start[1]));
      rect.setAttribute("width", Math.abs(p[0] - start[0])); rect.setAttribute("height", Math.abs(p[1] - start[1]));
    });
    svg.addEventListener("pointerup", (e) => {
      if (!start) return;
      const p = at(e), s = start; start = null;
      const bw = Math.abs(p[0] - s[0]), bh = Math.abs(p[1] - s[1]);
      if (bw < 3 || bh < 3) { rect.remove(); return; }
      // crop pixels -> image pixels, COCO [x, y, w, h]
      onBox?.({ image: v.image, bbox: [x0 + Math.min(p[0], s[0]), y0 + Math.min(p[1], s[1]), bw, bh].map((q) => Math.round(q * 10) / 10) });
    });
  }
  api(`/colonies/${colonyId}/views/crop`, { as: "blob", query: { image: v.image, size } })
    .then((b) => { img.src = URL.createObjectURL(b); }).catch(() => { img.alt += " (image not uploaded)"; });
  const caption = `${v.image}${v.detection_id ? " · detected" : " · sees its facets"}`;
  return el("figure", { class: "crop" }, frame, el("figcaption", {}, caption));
}

// The crops of a colony, as a node (filled as the views arrive). Errors are shown, never swallowed.
export function colonyCrops(api, colonyId, { limit = 6, boxTool = false, onBox, size = 384 } = {}) {
  const box = el("div", { class: "crops", "data-testid": "crops" }, el("span", { class: "muted" }, "finding the images that see it…"));
  api(`/colonies/${colonyId}/views`, { query: { limit } }).then((r) => {
    box.replaceChildren();
    if (!r.views.length) { box.append(el("p", { class: "muted" }, "No uploaded image sees this colony.")); return; }
    for (const v of r.views) box.append(cropFigure(api, colonyId, v, { boxTool, onBox, size }));
    box.dataset.ready = String(r.views.length);
  }).catch((e) => { box.replaceChildren(el("p", { class: "error", role: "alert" }, `${e.status ?? ""}: ${e.message}`)); });
  return box;
}
