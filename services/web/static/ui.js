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

// Every measured figure on the page: 3 significant digits (1.14, 0.566, 12.3), exponent outside 1e-3..1e4.
export function fmt(v, digits = 3) {
  if (v === undefined || v === null || v === "") return "";
  if (typeof v !== "number") return String(v);
  if (Number.isInteger(v) && Math.abs(v) < 1e6) return String(v);
  return Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(digits - 1) : Number(v.toPrecision(digits)).toString();
}

// Scores in per cent (AP): one decimal, always.
export const pct = (v) => (v === undefined || v === null ? "" : Number(v).toFixed(1));

// Degrees of latitude/longitude: 5 decimals (about a metre), not significant digits.
export const degrees = (v) => (v === undefined || v === null ? "" : Number(v).toFixed(5));

// A table from a header and rows of cells (text or nodes); `num`: indices of right-aligned numeric columns.
export function table(head, rows, { num = [], testid, cls } = {}) {
  const td = (tag, c, i) => el(tag, { class: num.includes(i) ? "num" : undefined }, c);
  return el("div", { class: "table-wrap" }, el("table", { "data-testid": testid, class: cls },
    el("thead", {}, el("tr", {}, ...head.map((h, i) => td("th", h, i)))),
    el("tbody", {}, ...rows.map((r) => el("tr", {}, ...r.map((c, i) => td("td", c ?? "", i)))))));
}

// The survey's scale in one plain sentence (core/units.py scale_sentence says the same for the command line).
export function scaleSentence(mpu, source) {
  let src = (source || "").trim();
  if (mpu == null) {
    const why = src.toLowerCase().startsWith("unknown") ? src.slice(7).replace(/^[\s:;,]+/, "") : src;
    return `unknown, so lengths stay in model units${why ? `: ${why}` : ""}`;
  }
  if (src === "user") src = "set by the user";
  else if (src === "") src = "where it came from is not recorded";
  else if (src.startsWith("cameras:")) src = `from the camera file: ${src.slice(8)}`;
  else if (src === "cameras") src = "from the camera file";
  return `${Number(mpu.toPrecision(6))} m per model unit, ${src}`;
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

// Every item of a list. The API answers each list in pages, {items, next_cursor}: one page would silently stop at
// its limit, so the cursor is followed to the last page. onPage(page) sees each page (the review queue's progress).
export async function allPages(api, path, query = {}, onPage = () => {}) {
  const items = [];
  let cursor = null;
  do {
    const page = await api(path, { query: { ...query, limit: 1000, cursor } });
    onPage(page);
    items.push(...page.items);
    cursor = page.next_cursor;
  } while (cursor);
  return items;
}
