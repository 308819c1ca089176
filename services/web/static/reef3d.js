// The reef in 3D: the survey's decimated mesh coloured by facet class, colonies as clickable boxes, cameras as
// small frusta (a toggle), a legend of the class colours. "Up" is the survey's up as its measurements derive it
// (GET /view/cameras `up`), so a chunk whose cameras look along +z is still seen from above, lit from the viewer.
// Coordinates are shown in the survey's units: metres when its scale is known, model units if not.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { allPages } from "/static/ui.js";

export const HELP = "Drag to orbit, wheel to zoom, right-drag (or Shift+drag) to pan. Keyboard (click the view first): "
  + "arrow keys pan, Shift+arrow keys orbit, + and - zoom, 0 fits the reef, f fits the selected colony.";
// The selected colony: a colour no class and no frustum has, so it cannot be mistaken for either.
export const HIGHLIGHT = [1.0, 0.17, 0.84];
const FRUSTUM = 0xffffff;

function parseViewMesh(buf) {
  const magic = new TextDecoder().decode(new Uint8Array(buf, 0, 8));
  if (magic !== "RLVM0002") throw new Error("not a reeflift view mesh (RLVM0002)");
  const dv = new DataView(buf);
  const nv = dv.getUint32(8, true), nf = dv.getUint32(12, true);
  const origin = [dv.getFloat64(16, true), dv.getFloat64(24, true), dv.getFloat64(32, true)];
  let off = 40;
  const vertices = new Float32Array(buf, off, nv * 3); off += nv * 12;  // offsets 40 and 40 + 12 V: 4-byte aligned
  const faces = new Uint32Array(buf, off, nf * 3); off += nf * 12;
  const cls = new Uint8Array(buf, off, nf); off += nf;
  const source = new Uint32Array(buf.slice(off, off + nf * 4));
  return { origin, vertices, faces, cls, source };
}

// Camera distance that shows a box of half-extents (hx, hy) across and hz deep, seen along -up.
function fitDistance(camera, hx, hy, hz) {
  const ty = Math.tan((camera.fov * Math.PI) / 360), tx = ty * camera.aspect;
  return Math.max(hx / tx, hy / ty) * 1.08 + hz;
}

export async function showReef(viewer, info, { api, surveyId, survey, selected, onPick, pickActive, onColony, colonies: given }) {
  const t0 = performance.now();
  const scale = survey.metres_per_unit || 1;
  const units = survey.metres_per_unit ? "m" : "model units";
  // The colonies (`given`: a promise of them from the caller, who walks them anyway) are walked page by page while
  // the mesh comes and is built; the first frame does not wait for them.
  const coloniesReady = given || allPages(api, "/colonies", { survey_id: surveyId });
  coloniesReady.catch(() => {});  // an error is reported where it is awaited, after the first frame
  const [buf, legend, cams] = await Promise.all([
    api(`/surveys/${surveyId}/view/mesh`, { as: "arraybuffer" }),
    api(`/surveys/${surveyId}/view/legend`),
    api(`/surveys/${surveyId}/view/cameras`).catch(() => ({ cameras: [], up: [0, 0, 1] })),
  ]);
  const m = parseViewMesh(buf);
  const up = new THREE.Vector3(...(cams.up || [0, 0, 1])).normalize();
  const colours = new Map(legend.classes.map((c) => [c.id, c.colour.map((x) => x / 255)]));
  const nf = m.faces.length / 3;
  const pos = new Float32Array(nf * 9), col = new Float32Array(nf * 9);
  // class id (uint8) -> its colour, looked up once per class rather than once per facet
  const lut = new Float32Array(256 * 3);
  for (let k = 0; k < 256; k++) lut.set(colours.get(k) || [0.55, 0.5, 0.42], 3 * k);
  const { vertices: mv, faces: mf, cls } = m;
  for (let f = 0, w = 0; f < nf; f++) {
    const c = 3 * cls[f], r = lut[c], g = lut[c + 1], b = lut[c + 2];
    for (let k = 0; k < 3; k++, w += 3) {
      const vi = 3 * mf[3 * f + k];
      pos[w] = mv[vi] * scale; pos[w + 1] = mv[vi + 1] * scale; pos[w + 2] = mv[vi + 2] * scale;
      col[w] = r; col[w + 1] = g; col[w + 2] = b;
    }
  }
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(pos, 3));
  geo.setAttribute("color", new THREE.BufferAttribute(col, 3));
  geo.computeVertexNormals();
  geo.computeBoundingSphere();
  // survey facet -> view facets standing for it (the view may be decimated): view facets ordered by survey facet
  // (a counting sort), built the first time a colony is highlighted, not before the first frame.
  let bySource = null;
  const viewFacets = (s) => {
    if (!bySource) {
      let n = 0;
      for (let f = 0; f < nf; f++) n = Math.max(n, m.source[f] + 1);
      const start = new Uint32Array(n + 1), order = new Uint32Array(nf);
      for (let f = 0; f < nf; f++) start[m.source[f] + 1]++;
      for (let k = 0; k < n; k++) start[k + 1] += start[k];
      const fill = start.slice(0, n);
      for (let f = 0; f < nf; f++) order[fill[m.source[f]]++] = f;
      bySource = { start, order, n };
    }
    return s >= 0 && s < bySource.n ? bySource.order.subarray(bySource.start[s], bySource.start[s + 1]) : [];
  };

  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
  renderer.setSize(viewer.clientWidth, viewer.clientHeight);
  viewer.prepend(renderer.domElement);
  renderer.domElement.tabIndex = 0;
  renderer.domElement.setAttribute("aria-label", "3D view of the reef");
  // Drawn on demand (a change of view, of highlight, of size), not every frame: an idle view costs nothing.
  let running = true, pending = false;
  const requestRender = () => {
    if (pending || !running) return;
    pending = true;
    requestAnimationFrame(() => { pending = false; if (running) renderer.render(scene, camera); });
  };
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x0b2530);
  const sky = new THREE.HemisphereLight(0xffffff, 0x334455, 1.1);
  sky.position.copy(up);  // the sky is up the survey's up, not +z
  scene.add(sky);
  const camera = new THREE.PerspectiveCamera(45, viewer.clientWidth / viewer.clientHeight, 1e-4, 1e4);
  camera.up.copy(up);
  // A light that travels with the viewer, a little above its eye: the reef is lit from the front.
  const head = new THREE.DirectionalLight(0xffffff, 1.7);
  head.position.set(0.3, 0.6, 1);
  camera.add(head, head.target);
  head.target.position.set(0, 0, -1);
  scene.add(camera);
  const reef = new THREE.Mesh(geo, new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide }));
  scene.add(reef);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.listenToKeyEvents(renderer.domElement);
  controls.addEventListener("change", requestRender);

  const camMean = cams.cameras.length ? cams.cameras.reduce((acc, k) => acc.add(new THREE.Vector3(k.pose[0][3], k.pose[1][3], k.pose[2][3])
    .multiplyScalar(scale).sub(new THREE.Vector3(...m.origin).multiplyScalar(scale))), new THREE.Vector3()).divideScalar(cams.cameras.length) : null;
  // The frame the view is fitted in: e1, e2 across the ground, up.
  const a = Math.abs(up.x) < 0.9 ? new THREE.Vector3(1, 0, 0) : new THREE.Vector3(0, 1, 0);
  const e1 = a.clone().addScaledVector(up, -a.dot(up)).normalize(), e2 = new THREE.Vector3().crossVectors(up, e1);
  const extents = (points) => {
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity], p = new THREE.Vector3();
    for (let i = 0; i < points.length; i += 3) {
      p.set(points[i], points[i + 1], points[i + 2]);
      const q = [p.dot(e1), p.dot(e2), p.dot(up)];
      for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], q[k]); hi[k] = Math.max(hi[k], q[k]); }
    }
    return { lo, hi };
  };
  // Look down the survey's up, tilted 25° so relief reads, at the box [lo, hi] (e1, e2, up coordinates).
  const fit = ({ lo, hi }, margin = 1) => {
    const c = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2), h = [0, 1, 2].map((k) => ((hi[k] - lo[k]) / 2) * margin);
    const centre = e1.clone().multiplyScalar(c[0]).addScaledVector(e2, c[1]).addScaledVector(up, c[2]);
    const d = fitDistance(camera, Math.max(h[0], 1e-6), Math.max(h[1] / Math.cos(0.44), 1e-6), h[2]);
    const dir = up.clone().multiplyScalar(Math.cos(0.44)).addScaledVector(e2, -Math.sin(0.44));
    controls.target.copy(centre);
    // Tighten on the box's projected corners (perspective makes the first distance a little generous).
    const corners = [];
    for (const i of [0, 1]) for (const j of [0, 1]) for (const k of [0, 1]) {
      corners.push(e1.clone().multiplyScalar(c[0] + (i ? h[0] : -h[0])).addScaledVector(e2, c[1] + (j ? h[1] : -h[1])).addScaledVector(up, c[2] + (k ? h[2] : -h[2])));
    }
    let dist = d;
    for (let it = 0; it < 3; it++) {
      camera.position.copy(centre).addScaledVector(dir, dist);
      camera.near = dist / 1000; camera.far = dist * 50; camera.updateProjectionMatrix();
      camera.lookAt(centre); camera.updateMatrixWorld();
      const ext = Math.max(...corners.map((q) => { const n = q.clone().project(camera); return Math.max(Math.abs(n.x), Math.abs(n.y)); }));
      if (!(ext > 0) || Math.abs(ext - 0.92) < 0.02) break;
      dist *= ext / 0.92;
    }
    controls.update();
    // which side of the reef the eye is on, against the cameras' (1: theirs, as it should be)
    if (camMean) viewer.dataset.eyeSide = String(Math.sign(camera.position.clone().sub(centre).dot(camMean.clone().sub(centre))));
  };
  const reefBox = extents(pos);
  fit(reefBox);

  // Colonies: box outlines coloured by class; an invisible solid box per colony is what clicks hit.
  const o = m.origin.map((x) => x * scale);
  let pickables = [], boxes = new Map(), colonies = [], current = null;
  const colonyGroup = new THREE.Group();
  scene.add(colonyGroup);
  const setColonies = (items) => {
    colonyGroup.clear();
    pickables = []; boxes = new Map(); colonies = items;
    for (const c of items) {
      const size = [c.xmax - c.xmin, c.ymax - c.ymin, c.zmax - c.zmin].map((v) => Math.max(v, 1e-6));
      const mid = [(c.xmin + c.xmax) / 2 - o[0], (c.ymin + c.ymax) / 2 - o[1], (c.zmin + c.zmax) / 2 - o[2]];
      const rgb = colours.get(c.class_id) || [0.8, 0.8, 0.8];
      const lines = new THREE.LineSegments(new THREE.EdgesGeometry(new THREE.BoxGeometry(...size)),
        new THREE.LineBasicMaterial({ color: new THREE.Color(...rgb) }));
      lines.position.set(...mid); lines.userData.rgb = rgb;
      const solid = new THREE.Mesh(new THREE.BoxGeometry(...size), new THREE.MeshBasicMaterial({ visible: false }));
      solid.position.set(...mid); solid.userData.colony = c;
      colonyGroup.add(lines, solid);
      pickables.push(solid); boxes.set(c.id, lines);
    }
    if (current) boxes.get(current.id)?.material.color.set(...HIGHLIGHT);
    requestRender();
  };
  // Cameras: a small frustum per image, pointing along the camera's +z (x right, y down).
  const frustumLen = geo.boundingSphere.radius * 0.04;
  const camLines = [];
  for (const cam of cams.cameras) {
    const P = cam.pose;
    const C = [P[0][3] * scale - o[0], P[1][3] * scale - o[1], P[2][3] * scale - o[2]];
    const half = Math.tan((cam.fov_y_deg * Math.PI) / 360) * frustumLen, aspect = cam.width / cam.height;
    const corners = [[-aspect, -1], [aspect, -1], [aspect, 1], [-aspect, 1]].map(([x, y]) => {
      const d = [x * half, y * half, frustumLen];
      return [0, 1, 2].map((i) => C[i] + P[i][0] * d[0] + P[i][1] * d[1] + P[i][2] * d[2]);
    });
    for (let k = 0; k < 4; k++) camLines.push(...C, ...corners[k], ...corners[k], ...corners[(k + 1) % 4]);
  }
  const frusta = new THREE.LineSegments(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: FRUSTUM, transparent: true, opacity: 0.45 }));
  frusta.geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(camLines), 3));
  frusta.visible = false;  // clutter until asked for
  scene.add(frusta);

  // Tools over the view: the frusta toggle and the legend of the classes this reef shows.
  const shown = new Set(m.cls);
  const legendBox = document.createElement("div");
  legendBox.className = "legend overlay-legend";
  legendBox.setAttribute("aria-label", "class colours");
  for (const c of legend.classes.filter((k) => shown.has(k.id))) {
    const row = document.createElement("div"), sw = document.createElement("span");
    sw.style.background = `rgb(${c.colour.join(",")})`;
    row.append(sw, c.name);
    legendBox.append(row);
  }
  const selRow = document.createElement("div"), selSw = document.createElement("span");
  selSw.style.background = `rgb(${HIGHLIGHT.map((x) => Math.round(255 * x)).join(",")})`;
  selRow.append(selSw, "selected colony");
  legendBox.append(selRow);
  const toggle = document.createElement("label");
  toggle.className = "frusta-toggle";
  const box = document.createElement("input");
  box.type = "checkbox"; box.name = "frusta";
  box.addEventListener("change", () => { frusta.visible = box.checked; requestRender(); });
  toggle.append(box, ` camera frusta (${cams.cameras.length})`);
  legendBox.prepend(toggle);
  viewer.append(legendBox);

  // The selected colony: its facets repainted in HIGHLIGHT, its box too, the view zoomed to it.
  // Facet layers drawn unlit over the reef (polygon offset), so shading never dims them towards a class colour:
  // "colony" (the selected one, HIGHLIGHT) and any the review view adds (facets picked to add or remove).
  const layers = new Map();
  const highlightFaces = (faceIds, rgb = HIGHLIGHT, name = "colony") => {
    let layer = layers.get(name);
    if (!layer) {
      layer = new THREE.Mesh(new THREE.BufferGeometry(), new THREE.MeshBasicMaterial({ side: THREE.DoubleSide,
        polygonOffset: true, polygonOffsetFactor: -2 - layers.size, polygonOffsetUnits: -2 - layers.size }));
      layers.set(name, layer); scene.add(layer);
    }
    const lit = [];
    for (const s of faceIds) for (const f of viewFacets(s)) lit.push(f);
    const p = new Float32Array(lit.length * 9);
    lit.forEach((f, i) => p.set(pos.subarray(9 * f, 9 * f + 9), 9 * i));
    layer.geometry.dispose();
    layer.geometry = new THREE.BufferGeometry();
    layer.geometry.setAttribute("position", new THREE.BufferAttribute(p, 3));
    layer.material.color.setRGB(...rgb, THREE.SRGBColorSpace);
    viewer.dataset[name === "colony" ? "highlighted" : `layer${name}`] = String(lit.length);
    requestRender();
    return lit.length;
  };
  const unlight = () => highlightFaces([]);
  const describe = (c) => `colony #${c.id}: ${c.class_name}, planar area ${c.planar_area.toPrecision(3)} ${c.units === "m" ? "m²" : "model units²"}`;
  const status = () => `${nf.toLocaleString()} facets shown (of ${legend.source_faces?.toLocaleString?.() ?? "?"}), ${colonies.length} colonies, ${cams.cameras.length} cameras; units: ${units}; ready in ${((performance.now() - t0) / 1000).toFixed(1)} s`;
  const colonyBox = (c) => extents([c.xmin, c.ymin, c.zmin, c.xmax, c.ymin, c.zmin, c.xmin, c.ymax, c.zmin, c.xmax, c.ymax, c.zmin,
    c.xmin, c.ymin, c.zmax, c.xmax, c.ymin, c.zmax, c.xmin, c.ymax, c.zmax, c.xmax, c.ymax, c.zmax].map((v, i) => v - o[i % 3]));
  const select = async (c, { zoom = false } = {}) => {
    if (current) boxes.get(current.id)?.material.color.set(...boxes.get(current.id).userData.rgb);
    current = c;
    info.replaceChildren();
    if (!c) { unlight(); info.append(status()); return; }
    boxes.get(c.id)?.material.color.set(...HIGHLIGHT);
    requestRender();
    const link = document.createElement("a"); link.href = `#/colonies/${c.id}`; link.textContent = describe(c); link.style.color = "#fff";
    info.append(link);
    if (zoom) fit(colonyBox(c), 1.8);
    const { face_ids: ids } = await api(`/colonies/${c.id}/faces`);
    if (current === c) highlightFaces(ids);
    viewer.dataset.selected = String(c.id);
  };

  const ray = new THREE.Raycaster(), ndc = new THREE.Vector2();
  let down = null;
  renderer.domElement.addEventListener("pointerdown", (e) => { down = [e.clientX, e.clientY]; });
  renderer.domElement.addEventListener("pointerup", (e) => {
    if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;
    const rect = renderer.domElement.getBoundingClientRect();
    ndc.set(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
    ray.setFromCamera(ndc, camera);
    if (onPick && (!pickActive || pickActive())) {  // facet picking: the survey facet under the pointer, and the point in mesh units
      const hit = ray.intersectObject(reef, false)[0];
      if (!hit) return;
      const f = hit.faceIndex;
      const point = [hit.point.x, hit.point.y, hit.point.z].map((v, k) => (v + o[k]) / scale);
      viewer.dataset.pickedFace = String(m.source[f]);
      onPick({ faceId: m.source[f], viewFace: f, point, shift: e.shiftKey });
      return;
    }
    const hit = ray.intersectObjects(pickables, false)[0];
    const c = hit ? hit.object.userData.colony : null;
    if (onColony) onColony(c); else select(c);
  });
  renderer.domElement.addEventListener("keydown", (e) => {
    const toTarget = controls.target.clone().sub(camera.position);
    if (e.key === "+" || e.key === "=") { camera.position.addScaledVector(toTarget, 0.2); controls.update(); }
    else if (e.key === "-" || e.key === "_") { camera.position.addScaledVector(toTarget, -0.25); controls.update(); }
    else if (e.key === "0") fit(reefBox);
    else if (e.key === "f" && current) fit(colonyBox(current), 1.8);
  });

  const onResize = () => { camera.aspect = viewer.clientWidth / viewer.clientHeight; camera.updateProjectionMatrix(); renderer.setSize(viewer.clientWidth, viewer.clientHeight); requestRender(); };
  window.addEventListener("resize", onResize);
  renderer.render(scene, camera);
  viewer.dataset.ready = "1";
  viewer.dataset.faces = String(nf);
  viewer.dataset.up = [up.x, up.y, up.z].map((v) => v.toFixed(3)).join(",");
  viewer.dataset.seconds = ((performance.now() - t0) / 1000).toFixed(2);
  info.replaceChildren(`${nf.toLocaleString()} facets shown; loading the colonies…`);
  setColonies(await coloniesReady);
  viewer.dataset.colonies = String(colonies.length);
  const first = selected ? colonies.find((c) => c.id === selected) || null : null;
  await select(first, { zoom: !!first });
  requestRender();
  const stop = () => { running = false; window.removeEventListener("resize", onResize); renderer.dispose();
    // Lose the WebGL context now, not when it is collected: a context still alive makes the next view's
    // WebGLRenderer wait seconds to start (2.4-4.3 s of a 6.7-11.4 s warm opening, chromium with SwiftShader).
    renderer.forceContextLoss();
  };
  // The review view drives the same view: refresh the colonies, focus one, paint picked facets.
  return Object.assign(stop, {
    setColonies, highlightFaces, fitReef: () => fit(reefBox),
    focus: (c) => select(c, { zoom: true }),
  });
}
