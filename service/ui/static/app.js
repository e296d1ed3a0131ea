// The /ui page: the scenes, a 3D view of one, a frame localised against it and the answer drawn
// (the mesh rendered at the answered pose over the frame, the camera in the 3D view). It talks
// to the public API only; admin actions send the admin token typed in the header.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { PLYLoader } from "three/addons/loaders/PLYLoader.js";

const $ = (id) => document.getElementById(id);
const state = { scene: null, scenes: [], samples: null, frame: null, answer: null, image: null, render: null };

function headers(admin) {
  const h = {};
  const key = $("api-key").value.trim();
  if (key) h["X-API-Key"] = key;
  const token = $("admin-token").value.trim();
  if (admin && token) h["Authorization"] = `Bearer ${token}`;
  return h;
}

async function api(path, options = {}, admin = false) {
  const r = await fetch(path, { ...options, headers: { ...headers(admin), ...(options.headers || {}) } });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail; } catch (_) { /* not JSON */ }
    throw new Error(`${r.status}: ${detail}`);
  }
  return r;
}

function say(id, text, kind = "") {
  const el = $(id);
  el.textContent = text;
  el.className = `status-line ${kind}`;
}

// ------------------------------------------------------------------ scenes
async function loadScenes() {
  try {
    state.scenes = (await (await api("/scenes")).json()).scenes;
  } catch (e) {
    say("scenes-status", e.message, "error");
    return;
  }
  const body = $("scenes").querySelector("tbody");
  body.replaceChildren();
  for (const s of state.scenes) {
    const tr = document.createElement("tr");
    tr.dataset.scene = s.scene_id;
    const learning = s.learning && s.learning.status !== "done" ? ` (learning ${Math.round(100 * s.learning.progress)} %)` : "";
    for (const text of [s.scene_id, s.version, s.vertices, s.methods.join(", ") + learning]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    const del = document.createElement("button");
    del.textContent = "delete";
    del.title = "remove the scene (admin token)";
    del.onclick = async (ev) => {
      ev.stopPropagation();
      if (!confirm(`remove scene ${s.scene_id}?`)) return;
      try { await api(`/admin/scenes/${s.scene_id}`, { method: "DELETE" }, true); await loadScenes(); }
      catch (e) { say("scenes-status", e.message, "error"); }
    };
    const td = document.createElement("td");
    td.append(del);
    tr.append(td);
    tr.onclick = () => selectScene(s.scene_id);
    body.append(tr);
  }
  say("scenes-status", `${state.scenes.length} scene(s)`);
  if (!state.scene && state.scenes.length) selectScene(state.scenes[0].scene_id);
}

function selectScene(id) {
  state.scene = id;
  for (const tr of $("scenes").querySelectorAll("tr[data-scene]")) tr.classList.toggle("selected", tr.dataset.scene === id);
  const info = state.scenes.find((s) => s.scene_id === id);
  const method = $("method");
  method.replaceChildren(new Option("default", ""));
  for (const m of info ? info.methods : []) method.append(new Option(m, m));
  $("view-scene").textContent = id;
  showMesh(id);
}

$("register-form").onsubmit = async (ev) => {
  ev.preventDefault();
  const form = new FormData(ev.target);
  const id = form.get("scene_id");
  for (const k of ["mesh", "frames"]) if (!form.get(k) || !form.get(k).size) form.delete(k);
  if (!form.get("up")) form.delete("up");
  form.delete("scene_id");
  say("scenes-status", `registering ${id} ...`);
  try {
    await api(`/admin/scenes/${id}`, { method: "PUT", body: form }, true);
    state.scene = id;
    await loadScenes();
    selectScene(id);
  } catch (e) { say("scenes-status", e.message, "error"); }
};

// ------------------------------------------------------------------ 3D view
const view = { renderer: null, camera: null, scene: null, controls: null, mesh: null, frustum: null };

function init3d() {
  const el = $("view3d");
  try {
    view.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (e) {
    say("view-status", `no WebGL here: ${e.message}`, "error");
    return;
  }
  view.renderer.setPixelRatio(window.devicePixelRatio);
  view.renderer.setSize(el.clientWidth, el.clientHeight);
  el.append(view.renderer.domElement);
  view.scene = new THREE.Scene();
  view.scene.background = new THREE.Color(0x20252c);
  view.camera = new THREE.PerspectiveCamera(50, el.clientWidth / el.clientHeight, 0.01, 200);
  view.controls = new OrbitControls(view.camera, view.renderer.domElement);
  const tick = () => { view.controls.update(); view.renderer.render(view.scene, view.camera); requestAnimationFrame(tick); };
  tick();
  window.addEventListener("resize", () => {
    view.camera.aspect = el.clientWidth / el.clientHeight;
    view.camera.updateProjectionMatrix();
    view.renderer.setSize(el.clientWidth, el.clientHeight);
  });
}

async function showMesh(id) {
  if (!view.scene) return;
  say("view-status", "loading the mesh ...");
  try {
    const buf = await (await api(`/scenes/${id}/mesh`)).arrayBuffer();
    const geometry = new PLYLoader().parse(buf);
    geometry.computeVertexNormals();
    if (view.mesh) view.scene.remove(view.mesh);
    // front faces only: a room's walls face inwards, so from outside one sees into it
    view.mesh = new THREE.Mesh(geometry, new THREE.MeshBasicMaterial({ vertexColors: true, side: THREE.FrontSide }));
    view.scene.add(view.mesh);
    geometry.computeBoundingBox();
    const box = geometry.boundingBox, centre = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3());
    const info = state.scenes.find((s) => s.scene_id === id);
    view.camera.up.set(0, 0, 1);
    if (info && info.up) view.camera.up.fromArray(info.up);
    view.camera.position.copy(centre).add(new THREE.Vector3(size.x, -size.y, size.z).multiplyScalar(0.9));
    view.controls.target.copy(centre);
    say("view-status", `${geometry.attributes.position.count} vertices; drag to turn, scroll to zoom`);
  } catch (e) { say("view-status", e.message, "error"); }
}

function showCamera(pose, intr, width, height) {
  if (!view.scene) return;
  if (view.frustum) view.scene.remove(view.frustum);
  const d = 0.4;
  const corners = [[0, 0], [width, 0], [width, height], [0, height]].map(([u, v]) =>
    [(u - intr.cx) / intr.fx * d, (v - intr.cy) / intr.fy * d, d]);
  const toWorld = ([x, y, z]) => new THREE.Vector3(
    pose[0][0] * x + pose[0][1] * y + pose[0][2] * z + pose[0][3],
    pose[1][0] * x + pose[1][1] * y + pose[1][2] * z + pose[1][3],
    pose[2][0] * x + pose[2][1] * y + pose[2][2] * z + pose[2][3]);
  const apex = toWorld([0, 0, 0]), c = corners.map(toWorld);
  const points = [];
  for (let i = 0; i < 4; i++) points.push(apex, c[i], c[i], c[(i + 1) % 4]);
  view.frustum = new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(points),
                                        new THREE.LineBasicMaterial({ color: 0xff3355 }));
  view.scene.add(view.frustum);
}

// ------------------------------------------------------------------ frames
async function loadSamples() {
  try {
    state.samples = await (await api("/ui/samples")).json();
  } catch (_) { return; }
  const select = $("sample");
  select.replaceChildren(...state.samples.frames.map((f) => new Option(f, f)));
}

$("use-sample").onclick = async () => {
  const s = state.samples, name = $("sample").value;
  if (!s || !name) return;
  const [rgb, depth] = await Promise.all([`${name}.color.jpg`, `${name}.depth.png`].map(
    async (f) => (await api(`/ui/samples/${f}`)).blob()));
  const intr = s.intrinsics;
  for (const k of ["fx", "fy", "cx", "cy"]) $(k).value = intr[k];
  state.frame = { rgb, depth, name };
  if (state.scenes.some((x) => x.scene_id === s.scene_id)) selectScene(s.scene_id);
  await showImage(rgb);
  say("result", `${name} of the sample scene: press localise`);
};

for (const id of ["rgb", "depth"]) {
  $(id).onchange = () => {
    const rgb = $("rgb").files[0], depth = $("depth").files[0];
    state.frame = rgb ? { rgb, depth, name: rgb.name } : null;
    if (rgb) showImage(rgb);
  };
}

async function showImage(blob) {
  state.image = await createImageBitmap(blob);
  state.render = null;
  draw();
}

function draw() {
  const canvas = $("overlay"), img = state.image;
  if (!img) return;
  canvas.width = img.width;
  canvas.height = img.height;
  const ctx = canvas.getContext("2d");
  ctx.globalAlpha = 1;
  ctx.drawImage(img, 0, 0);
  if (state.render) {
    ctx.globalAlpha = $("blend").value / 100;
    ctx.drawImage(state.render, 0, 0, img.width, img.height);
    ctx.globalAlpha = 1;
  }
  canvas.dataset.overlay = state.render ? "drawn" : "";
}
$("blend").oninput = draw;

// ------------------------------------------------------------------ localisation
$("localize-form").onsubmit = async (ev) => {
  ev.preventDefault();
  if (!state.scene) { say("result", "register or pick a scene first", "error"); return; }
  if (!state.frame) { say("result", "pick a sample frame or choose an rgb image", "error"); return; }
  const intr = Object.fromEntries(["fx", "fy", "cx", "cy"].map((k) => [k, parseFloat($(k).value)]));
  if (Object.values(intr).some((v) => !Number.isFinite(v))) { say("result", "fx, fy, cx and cy are needed", "error"); return; }
  const form = new FormData();
  form.append("rgb", state.frame.rgb, "rgb");
  if (state.frame.depth) form.append("depth", state.frame.depth, "depth.png");
  for (const [k, v] of Object.entries(intr)) form.append(k, v);
  if ($("method").value) form.append("method", $("method").value);
  say("result", "localising ...");
  let answer;
  try {
    answer = await (await api(`/scenes/${state.scene}/localize`, { method: "POST", body: form })).json();
  } catch (e) { say("result", e.message, "error"); return; }
  state.answer = answer;
  const conf = answer.confidence.toFixed(2);
  say("result", answer.pose
    ? `${answer.status}${answer.reason ? ` (${answer.reason})` : ""}: confidence ${conf}, ${answer.method}, ` +
      `${answer.timing_ms.total.toFixed(0)} ms`
    : `failed: ${answer.reason}`, answer.status);
  $("result").dataset.status = answer.status;
  $("timing").textContent = (answer.pose ? "pose (camera-to-world)\n" +
    answer.pose.map((row) => row.map((x) => x.toFixed(4).padStart(9)).join(" ")).join("\n") + "\n\n" : "") +
    "timing_ms " + JSON.stringify(answer.timing_ms);
  if (!answer.pose || !state.image) return;
  const w = state.image.width, h = state.image.height;
  const scale = Math.min(1, 1920 / w, 1080 / h);
  const rw = Math.round(w * scale), rh = Math.round(h * scale);
  const q = new URLSearchParams({ pose: JSON.stringify(answer.pose), fx: intr.fx * scale, fy: intr.fy * scale,
                                  cx: Math.min(intr.cx * scale, rw - 1), cy: Math.min(intr.cy * scale, rh - 1),
                                  width: rw, height: rh });
  try {
    state.render = await createImageBitmap(await (await api(`/scenes/${state.scene}/render?${q}`)).blob());
  } catch (e) { say("result", e.message, "error"); return; }
  draw();
  showCamera(answer.pose, intr, w, h);
};

init3d();
loadScenes();
loadSamples();
