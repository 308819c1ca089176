// Small DOM helpers: elements built from data (never innerHTML), number formatting with units, a bar chart.

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
    else if (k === "value") node.value = v;
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) if (c !== undefined && c !== null && c !== "") node.append(c instanceof Node ? c : String(c));
  return node;
}

export function clear(node) { while (node.firstChild) node.firstChild.remove(); }

export function fmt(v, digits = 3) {
  if (v === undefined || v === null || v === "") return "";
  if (typeof v !== "number") return String(v);
  return Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(digits - 1) : Number(v.toPrecision(digits + 1)).toString();
}

// "m" -> m, m², m³; "model" -> model units (never metres when the scale is unknown).
export function unitOf(units, power) {
  const sup = { 1: "", 2: "²", 3: "³" }[power] ?? "";
  return units === "m" ? `m${sup}` : `model units${sup}`;
}

// A labelled bar chart on a canvas, with the figures as text beside it for screen readers.
export function chart(items, what) {
  const w = 640, h = 40 + 28 * items.length;
  const canvas = el("canvas", { width: w, height: h, role: "img", "aria-label": `${what} per survey: ` + items.map((i) => `${i.label} ${i.value}`).join(", ") });
  const g = canvas.getContext("2d");
  const max = Math.max(1, ...items.map((i) => i.value));
  g.font = "13px system-ui"; g.fillStyle = "#102a33";
  items.forEach((it, k) => {
    const y = 20 + 28 * k;
    g.fillStyle = "#102a33"; g.fillText(it.label, 4, y + 14);
    const bw = ((w - 360) * it.value) / max;  // room for the figure after the longest bar
    g.fillStyle = "#0a6e8a"; g.fillRect(240, y, bw, 18);
    g.fillStyle = "#102a33"; g.fillText(`${it.value} ${what}`, 246 + bw, y + 14);
  });
  return canvas;
}
