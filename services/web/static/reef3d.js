// The reef in 3D: the survey's decimated mesh coloured by facet class, colonies as clickable boxes, cameras as
// small frusta. Coordinates are shown in the survey's units: metres when its scale is known, model units if not.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

function parseViewMesh(buf) {
  const magic = new TextDecoder().decode(new Uint8Array(buf, 0, 8));
  if (magic !== "RLVM0001") throw new Error("not a reeflift view mesh");
  const dv = new DataView(buf);
  const nv = dv.getUint32(8, true), nf = dv.getUint32(12, true);
  const origin = [dv.getFloat64(16, true), dv.getFloat64(24, true), dv.getFloat64(32, true)];
  let off = 40;
  const vertices = new Float32Array(buf.slice(off, off + nv * 12)); off += nv * 12;
  const faces = new Uint32Array(buf.slice(off, off + nf * 12)); off += nf * 12;
  const cls = new Uint8Array(buf, off, nf);
  return { origin, vertices, faces, cls };
}

export async function showReef(viewer, info, { api, surveyId, survey, selected }) {
  const t0 = performance.now();
  const scale = survey.metres_per_unit || 1;
  const units = survey.metres_per_unit ? "m" : "model units";
  const [buf, legend, cams, page] = await Promise.all([
    api(`/surveys/${surveyId}/view/mesh`, { as: "arraybuffer" }),
    api(`/surveys/${surveyId}/view/legend`),
    api(`/surveys/${surveyId}/view/cameras`).catch(() => ({ cameras: [] })),
    api("/colonies", { query: { survey_id: surveyId, limit: 1000 } }),
  ]);
  const m = parseViewMesh(buf);
  const colours = new Map(legend.classes.map((c) => [c.id, c.colour.map((x) => x / 255)]));
  const nf = m.faces.length / 3;
  const pos = new Float32Array(nf * 9), col = new Float32Array(nf * 9);
  for (let f = 0; f < nf; f++) {
    const c = colours.get(m.cls[f]) || [0.55, 0.5, 0.42];
    for (let k = 0; k < 3; k++) {
      const vi = m.faces[3 * f + k];
      for (let a = 0; a < 3; a++) { pos[9 * f + 3 * k + a] = m.vertices[3 * vi + a] * scale; col[9 * f + 3 * k + a] = c[a]; }
    }
  }
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(pos, 3));
  geo.setAttribute("color", new THREE.BufferAttribute(col, 3));
  geo.computeVertexNormals();
  geo.computeBoundingSphere();

  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
  renderer.setSize(viewer.clientWidth, viewer.clientHeight);
  viewer.prepend(renderer.domElement);
  renderer.domElement.tabIndex = 0;
  renderer.domElement.setAttribute("aria-label", "3D view of the reef");
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x0b2530);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x334455, 1.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.6); sun.position.set(1, 0.5, 2); scene.add(sun);
  scene.add(new THREE.Mesh(geo, new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide })));

  const r = geo.boundingSphere.radius, centre = geo.boundingSphere.center;
  const camera = new THREE.PerspectiveCamera(45, viewer.clientWidth / viewer.clientHeight, r / 1000, r * 20);
  camera.up.set(0, 0, 1);
  camera.position.set(centre.x, centre.y - 1.6 * r, centre.z + 1.4 * r);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(centre);
  controls.listenToKeyEvents(renderer.domElement);
  controls.update();

  // Colonies: box outlines coloured by class; an invisible solid box per colony is what clicks hit.
  const o = m.origin.map((x) => x * scale);
  const pickables = [];
  const boxes = new Map();
  for (const c of page.items) {
    const size = [c.xmax - c.xmin, c.ymax - c.ymin, c.zmax - c.zmin];
    const mid = [(c.xmin + c.xmax) / 2 - o[0], (c.ymin + c.ymax) / 2 - o[1], (c.zmin + c.zmax) / 2 - o[2]];
    const rgb = colours.get(c.class_id) || [1, 1, 1];
    const lines = new THREE.LineSegments(new THREE.EdgesGeometry(new THREE.BoxGeometry(...size)),
      new THREE.LineBasicMaterial({ color: new THREE.Color(...rgb) }));
    lines.position.set(...mid);
    const solid = new THREE.Mesh(new THREE.BoxGeometry(...size), new THREE.MeshBasicMaterial({ visible: false }));
    solid.position.set(...mid); solid.userData.colony = c;
    scene.add(lines, solid);
    pickables.push(solid); boxes.set(c.id, lines);
  }
  // Cameras: a small frustum per image, pointing along the camera's +z (x right, y down).
  const frustumLen = r * 0.04;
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
  if (camLines.length) {
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(camLines), 3));
    scene.add(new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: 0xffffff, transparent: true, opacity: 0.5 })));
  }

  const describe = (c) => `colony #${c.id}: ${c.class_name}, planar area ${c.planar_area.toPrecision(3)} ${c.units === "m" ? "m²" : "model units²"}`;
  let current = null;
  const select = (c) => {
    if (current) boxes.get(current.id)?.material.color.set(...(colours.get(current.class_id) || [1, 1, 1]));
    current = c;
    info.replaceChildren();
    if (!c) { info.append(status()); return; }
    boxes.get(c.id)?.material.color.set(1, 1, 1);
    const a = document.createElement("a"); a.href = `#/colonies/${c.id}`; a.textContent = describe(c); a.style.color = "#fff";
    info.append(a);
  };
  const status = () => `${nf.toLocaleString()} facets shown (of ${legend.source_faces?.toLocaleString?.() ?? "?"}), ${page.items.length} colonies, ${cams.cameras.length} cameras; units: ${units}; ready in ${((performance.now() - t0) / 1000).toFixed(1)} s`;

  const ray = new THREE.Raycaster(), ndc = new THREE.Vector2();
  let down = null;
  renderer.domElement.addEventListener("pointerdown", (e) => { down = [e.clientX, e.clientY]; });
  renderer.domElement.addEventListener("pointerup", (e) => {
    if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;
    const rect = renderer.domElement.getBoundingClientRect();
    ndc.set(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
    ray.setFromCamera(ndc, camera);
    const hit = ray.intersectObjects(pickables, false)[0];
    select(hit ? hit.object.userData.colony : null);
  });

  let running = true;
  const loop = () => { if (!running) return; controls.update(); renderer.render(scene, camera); requestAnimationFrame(loop); };
  const onResize = () => { camera.aspect = viewer.clientWidth / viewer.clientHeight; camera.updateProjectionMatrix(); renderer.setSize(viewer.clientWidth, viewer.clientHeight); };
  window.addEventListener("resize", onResize);
  renderer.render(scene, camera);
  viewer.dataset.ready = "1";
  viewer.dataset.faces = String(nf);
  viewer.dataset.seconds = ((performance.now() - t0) / 1000).toFixed(2);
  select(selected ? page.items.find((c) => c.id === selected) || null : null);
  loop();
  return () => { running = false; window.removeEventListener("resize", onResize); renderer.dispose(); };
}
