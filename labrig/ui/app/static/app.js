// labrig app: the page. Plain JavaScript, no library; every request goes to the app's own server.
"use strict";

const U1 = [1 / Math.SQRT2, -1 / Math.SQRT2, 0];
const U2 = [1 / Math.sqrt(6), 1 / Math.sqrt(6), -2 / Math.sqrt(6)];
const N = [1 / Math.sqrt(3), 1 / Math.sqrt(3), 1 / Math.sqrt(3)];
const MAX_R = 0.98;
const $ = (id) => document.getElementById(id);
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const unit = (v) => { const n = Math.hypot(...v); return v.map((x) => x / n); };

// The convention (docs/app.md): a handle (p1, p2) is the unit vector p1 U1 + p2 U2 + sqrt(1 - |p|^2) N.
function vecFromPlane(p1, p2) {
  let r = Math.hypot(p1, p2);
  if (r > MAX_R) { p1 *= MAX_R / r; p2 *= MAX_R / r; r = MAX_R; }
  const n = Math.sqrt(Math.max(0, 1 - r * r));
  return [0, 1, 2].map((k) => p1 * U1[k] + p2 * U2[k] + n * N[k]);
}
function planeFromVec(v) { const u = unit(v); return [dot(u, U1), dot(u, U2)]; }

// ``&classic=1`` (bench/app_latency.py's baseline): the page as it was before it made maps and JND changes itself
const CLASSIC = new URLSearchParams(location.search).get("classic") === "1";
const S = {
  info: null,
  basis: { melanin: [0, 0, 1], hemoglobin: [0, 1, 0] },
  edit: { scale: 2, target: "", melanin: 0, hemoglobin: 0, shading: 0, max_gain: 2 },
  undo: [],
  active: "melanin",
  view: { s: 1, tx: 0, ty: 0 },
  regionMode: false,
  brushMode: false,
  paint: { strokes: [], cur: null },
  current: null, // the region history's selected run (index in allRuns()), null: the latest
  dims: { w: 1, h: 1, f: 1 },
  paintWaiters: { maps: [], edited: [], composed: [], maps_local: [] },
  latency: [],
  drawn: { reference: null },
};
const storeKey = () => "labrig-app:" + (S.info ? S.info.path + ":" + S.info.width + "x" + S.info.height : "");

// The region history: the runs an earlier save kept (not run again in this opening), then this opening's.
function allRuns() { return [...(S.info.saved_runs || []), ...S.info.runs]; }
function currentIndex() { const n = allRuns().length; return S.current == null || S.current >= n ? n - 1 : S.current; }
function currentRun() { return allRuns()[currentIndex()]; }
// what the server needs to know of the selection (null: the latest run, its default)
function runBody() { return S.current == null ? {} : { run: currentIndex() }; }

function status(msg, err) { const s = $("status"); s.textContent = msg; s.className = err ? "err" : ""; }

async function api(path, body) {
  const r = await fetch(path, body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  const ct = r.headers.get("Content-Type") || "";
  if (!r.ok) {
    const e = new Error(ct.includes("json") ? (await r.json()).error : await r.text());
    e.status = r.status;
    throw e;
  }
  return ct.includes("json") ? r.json() : r.arrayBuffer();
}

function unpack(buf) {
  const n = new DataView(buf).getUint32(0, true);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const base = 4 + n;
  head.images = {};
  for (const v of head.views) {
    // 16-bit codes of three channels (a JND change's parts, below), else RGBA pixels
    const at = base + v.offset, n = v.width * v.height;
    head.images[v.name] = v.format === "u16x3" ? { meta: v, codes: new Uint16Array(buf.slice(at, at + n * 6)) }
      : v.format === "f64x3" ? { meta: v, values: new Float64Array(buf.slice(at, at + n * 24)) }
        : v.format === "u8" ? { meta: v, codes: new Uint8Array(buf.slice(at, at + n)) }
          : { meta: v, img: new ImageData(new Uint8ClampedArray(buf, at, n * 4), v.width, v.height) };
  }
  return head;
}

// Every view's canvas holds the level-0 preview frame; a view comes as a patch (its skin box) at its own
// level, put in place (level 0) or drawn scaled (a coarser level, while dragging).
const scratch = document.createElement("canvas");
function canvasOf(name) { return document.querySelector(`canvas[data-view="${name}"]`); }
function sizeCanvas(c) {
  const L0 = S.info.levels[0];
  if (c.width !== L0.width || c.height !== L0.height) { c.width = L0.width; c.height = L0.height; }
  c.style.width = S.dims.w + "px"; c.style.height = S.dims.h + "px";
}
function paint(name, v) {
  const c = canvasOf(name), m = v.meta, f0 = S.info.levels[0].factor;
  sizeCanvas(c);
  const g = c.getContext("2d");
  if (m.factor === f0) { g.putImageData(v.img, m.x, m.y); return; }
  scratch.width = m.width; scratch.height = m.height;
  scratch.getContext("2d").putImageData(v.img, 0, 0);
  const r = m.factor / f0;
  g.imageSmoothingEnabled = true;
  g.drawImage(scratch, m.x * r, m.y * r, m.width * r, m.height * r);
}

// After the next frame is painted (rAF runs before the paint; a task queued from it runs after).
function afterPaint() { return new Promise((res) => requestAnimationFrame(() => setTimeout(res, 0))); }

// Request channels, one per set of views (the maps; the edited preview): one request in flight each, and while it
// is, only the newest pending request is kept (latest wins). A basis change sends both at once (the server runs
// them side by side: the maps need no FFT and do not wait for the edit). Every request takes a sequence number
// (S.seq, one count for both channels): a response older than the last one painted on its views is dropped, and a
// check (the vector table) older than the last one shown is not shown, so no late response paints over a newer one.
// ``level``: the edited preview's level (edited) or the maps' map_level (maps): 1 (0.25 MP) while dragging.
const channels = { maps: { busy: false, next: null }, edited: { busy: false, next: null } };
S.seq = 0;
S.shown = { maps: 0, edited: 0, check: 0 };
S.trace = []; // [channel, seq, level, painted] of each response, in order of arrival (the browser tests read it)
function request(ch, level, t0, localSeq) {
  // the maps painted here first (below; ``localSeq``: by the caller, after the requests), the server's numbers and
  // check follow
  const local = ch === "maps" && (localSeq ? true : localMaps(t0));
  channels[ch].next = { seq: ++S.seq, level, t0, local, basis: structuredClone(S.basis), edit: structuredClone(S.edit) };
  pump(ch);
}
async function pump(ch) {
  const c = channels[ch];
  if (c.busy || !c.next) return;
  const job = c.next; c.next = null; c.busy = true;
  try {
    const maps = ch === "maps", views = maps ? ["melanin", "hemoglobin", "shading"] : ["edited"];
    const body = { basis: job.basis, edit: editBody(job.edit), level: maps ? 0 : job.level, map_level: maps ? job.level : 0, views, ...runBody() };
    // the parts of a JND change (below), unless the page has those of this basis and edit (a JND release)
    if (!maps && job.level === 0 && !CLASSIC && !(S.composeA && S.compose && S.compose.key === composeKey(job.basis, job.edit))) {
      body.compose = S.composeA ? true : "base";
    }
    if (maps && job.local) body.pixels = false; // the page made these maps: their numbers and the check only
    const tSend = performance.now();
    const r = await fetch("/api/render", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
    const tHead = performance.now();
    if (!r.ok) { const ct = r.headers.get("Content-Type") || ""; const e = new Error(ct.includes("json") ? (await r.json()).error : await r.text()); e.status = r.status; throw e; }
    const buf = await r.arrayBuffer();
    const tResp = performance.now();
    const fresh = job.seq > S.shown[ch];
    S.trace.push([ch, job.seq, job.level, fresh]);
    if (S.trace.length > 200) S.trace.shift();
    if (!fresh) return; // a newer response is on these views already
    S.shown[ch] = job.seq;
    const h = unpack(buf);
    const tUnp = performance.now();
    // the maps of this basis made here are the same pixels at level 0: not put again (nor a coarser level's)
    if (!(maps && S.localMaps === mapsKey(job.basis))) for (const v of views) if (h.images[v]) paint(v, h.images[v]);
    const tPut = performance.now();
    if (maps) showMaps(h); else $("edited-level").textContent = `(skin box ${h.views[0].width}x${h.views[0].height} at 1/${h.factor} scale)`;
    if (!maps && h.compose && h.images.compose_w) keepCompose(job, h);
    if (job.seq > S.shown.check) { S.shown.check = job.seq; showCheck(h.check); }
    await afterPaint();
    const ms = performance.now() - job.t0;
    S.latency.push({ ch, level: job.level, ms, server: h.server_ms.total });
    $("timing").textContent = `last ${ch} paint: ${ms.toFixed(0)} ms input to pixels (server ${h.server_ms.total.toFixed(0)} ms, level ${job.level})`;
    const w = S.paintWaiters[ch]; S.paintWaiters[ch] = [];
    for (const f of w) f({ ms, level: job.level, server: h.server_ms.total, t0: job.t0, response: tResp - job.t0, put: tPut - job.t0,
      send: tSend - job.t0, head: tHead - job.t0, unpacked: tUnp - job.t0 });
    status("ready");
  } catch (e) {
    status(e.message, true);
    const w = S.paintWaiters[ch]; S.paintWaiters[ch] = [];
    for (const f of w) f({ error: e.message });
  } finally {
    c.busy = false;
    if (c.next) pump(ch);
  }
}
function waitPaint(ch, level) {
  return new Promise((res) => {
    const f = (r) => { if (r.error || r.level === level) res(r); else S.paintWaiters[ch].push(f); };
    S.paintWaiters[ch].push(f);
  });
}
function editBody(e) {
  const b = { melanin: e.melanin, hemoglobin: e.hemoglobin, shading: e.shading, max_gain: e.max_gain };
  if (e.target && e.target.trim()) b.target = e.target.trim(); else b.scale = e.scale;
  return b;
}

function showMaps(h) {
  for (const k of ["melanin", "hemoglobin", "shading"]) {
    const r = h.ranges[k], s = h.stats[k];
    if (r) $("range-" + k).textContent = `${r[0].toFixed(3)} .. ${r[1].toFixed(3)} (1-99 %), mean ${s.mean.toFixed(3)}, sd ${s.std.toFixed(3)}`;
  }
}
function fmt(v) { return v == null ? "-" : v.map((x) => x.toFixed(4)).join(", "); }
function showCheck(c) {
  const tb = $("vectors").querySelector("tbody");
  const ica = currentRun();
  const row = (name, v, cls, a, b) => `<tr><td class="${cls}">${name}</td>${v ? v.map((x) => `<td>${x.toFixed(4)}</td>`).join("") : "<td>-</td><td>-</td><td>-</td>"}<td>${a == null ? "" : a.toFixed(2) + "&deg;"}</td><td>${b == null ? "" : b.toFixed(2) + "&deg;"}</td></tr>`;
  tb.innerHTML = [
    row("user b_M", S.basis.melanin, "m", c.to_ica_deg && c.to_ica_deg.melanin, c.to_default_deg.melanin),
    row("user b_H", S.basis.hemoglobin, "h", c.to_ica_deg && c.to_ica_deg.hemoglobin, c.to_default_deg.hemoglobin),
    row("ICA b_M", ica.melanin, "m"), row("ICA b_H", ica.hemoglobin, "h"),
    row("default b_M", S.info.default.melanin, "m"), row("default b_H", S.info.default.hemoglobin, "h"),
    ...(refRecord() && c.reference ? [row("Hb ref", refRecord().hemoglobin, "ref", c.reference.to_ica_deg, c.reference.to_default_deg)] : []),
  ].join("");
  S.refAngles = c.reference || null;
  showReference();
  const p = $("check");
  p.className = c.physical ? "" : "bad";
  p.innerHTML = `user basis: ${c.physical ? "physical (no negative component)" : "UNPHYSICAL (a negative component)"}; ` +
    `condition ${c.condition.toFixed(1)}; angle M-H ${c.angle_mh_deg.toFixed(2)}&deg;<br>ICA (${currentIndex() === allRuns().length - 1 ? "latest run" : "region " + (currentIndex() + 1) + " of " + allRuns().length}): score ` +
    `${ica.score_deg == null ? "-" : ica.score_deg.toFixed(3) + "&deg;"}, ${ica.physical == null ? "no estimate" : ica.physical ? "physical" : "unphysical"}; ` +
    `policy: ${ica.choice} (${ica.reason})`;
  drawScatter();
}

// ------------------------------------------------------------------ scatter and handles
function scatterGeom() { const c = $("scatter"); return { c, cx: c.width / 2, cy: c.height / 2, R: c.width / 2 - 12 }; }
function drawScatter() {
  const { c, cx, cy, R } = scatterGeom();
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#333"; g.beginPath(); g.arc(cx, cy, R, 0, 2 * Math.PI); g.moveTo(cx - R, cy); g.lineTo(cx + R, cy); g.moveTo(cx, cy - R); g.lineTo(cx, cy + R); g.stroke();
  const pts = S.info.scatter.points, sc = 0.8 * R / (S.info.scatter.spread || 1);
  g.fillStyle = "rgba(200,200,200,0.35)";
  for (let i = 0; i < pts.length; i += 2) g.fillRect(cx + pts[i] * sc, cy - pts[i + 1] * sc, 1.5, 1.5);
  const ica = currentRun();
  const handle = (v, col, style, label) => {
    if (!v) return;
    const [p1, p2] = planeFromVec(v);
    const x = cx + p1 * R, y = cy - p2 * R;
    g.strokeStyle = col; g.fillStyle = col; g.setLineDash(style === "dash" ? [5, 4] : []);
    g.beginPath(); g.moveTo(cx, cy); g.lineTo(x, y); g.stroke(); g.setLineDash([]);
    g.beginPath(); g.arc(x, y, style === "user" ? 7 : 5, 0, 2 * Math.PI);
    if (style === "user") g.fill(); else g.stroke();
    if (label) { g.fillStyle = "#fff"; g.fillText(label, x + 9, y - 6); }
  };
  handle(S.info.default.melanin, "#ff9e57", "hollow"); handle(S.info.default.hemoglobin, "#ff5a7a", "hollow");
  handle(ica.melanin, "#ff9e57", "dash"); handle(ica.hemoglobin, "#ff5a7a", "dash");
  if (S.info.saved && S.info.saved.basis) {
    for (const [k, col] of [["melanin", "#ff9e57"], ["hemoglobin", "#ff5a7a"]]) {
      const [p1, p2] = planeFromVec(S.info.saved.basis[k]);
      g.strokeStyle = col; g.strokeRect(cx + p1 * R - 5, cy - p2 * R - 5, 10, 10);
    }
  }
  handle(S.basis.melanin, "#ff9e57", "user", S.active === "melanin" ? "M*" : "M");
  handle(S.basis.hemoglobin, "#ff5a7a", "user", S.active === "hemoglobin" ? "H*" : "H");
  drawReference(g, cx, cy, R);
}

// The third handle: the hemoglobin direction measured by pressure blanching (docs/app.md), a line from the origin
// to its handle with a wedge of +- its in-plane sigma out to the rim; drawn over the others, hollow, not draggable.
const REF_COLOUR = "#4dd0e1";
function refRecord() { const r = S.info && S.info.reference; return r && r.record ? r.record : null; }
function drawReference(g, cx, cy, R) {
  const rec = refRecord();
  S.drawn = S.drawn || {};
  S.drawn.reference = null;
  if (!rec) return;
  const [p1, p2] = rec.handle, th = Math.atan2(p2, p1), sg = (rec.plane_sigma_deg || 0) * Math.PI / 180;
  const x = cx + p1 * R, y = cy - p2 * R;
  // canvas angles run clockwise (y down): the plane's angle th is -th on the canvas
  g.fillStyle = "rgba(77,208,225,0.18)";
  g.beginPath(); g.moveTo(cx, cy); g.arc(cx, cy, R, -th - sg, -th + sg); g.closePath(); g.fill();
  g.strokeStyle = REF_COLOUR; g.lineWidth = 1.5; g.setLineDash([2, 3]);
  g.beginPath(); g.moveTo(cx, cy); g.lineTo(x, y); g.stroke(); g.setLineDash([]);
  g.beginPath(); g.moveTo(x, y - 7); g.lineTo(x + 7, y); g.lineTo(x, y + 7); g.lineTo(x - 7, y); g.closePath(); g.stroke();
  g.lineWidth = 1;
  g.fillStyle = REF_COLOUR; g.fillText("Hb ref", x + 9, y + 14);
  S.drawn.reference = { x, y, angle_deg: th * 180 / Math.PI, wedge_deg: [(th - sg) * 180 / Math.PI, (th + sg) * 180 / Math.PI] };
}
function deg(v, d) { return v == null ? "-" : v.toFixed(d === undefined ? 2 : d) + "\u00b0"; }
function showReference() {
  const ref = S.info.reference || { record: null, reason: "no hemoglobin reference" }, rec = ref.record, p = $("reference-line");
  $("use-reference").hidden = !rec;
  if (!rec) { p.textContent = ref.reason || "no hemoglobin reference"; p.className = "small"; return; }
  const a = S.refAngles || {}, v = rec.hemoglobin;
  const from = ref.source === "session" ? "measured on this session" : `from ${ref.file}`;
  p.textContent = `${from}: b_H (${v.map((x) => x.toFixed(4)).join(", ")}), in-plane angle ${deg(rec.plane_angle_deg)} \u00b1 ${deg(rec.plane_sigma_deg)}` +
    `${rec.sigma_deg == null ? "" : " (rms " + deg(rec.sigma_deg) + ")"}, SNR ${rec.snr == null ? "-" : rec.snr.toFixed(1)}; ` +
    `angle to your b_H ${deg(a.to_user_deg)}, to ICA ${deg(a.to_ica_deg)}, to default ${deg(a.to_default_deg)}` +
    `${rec.angle_to_truth_deg == null ? "" : ", to the simulated truth " + deg(rec.angle_to_truth_deg)}; ` +
    `warnings: ${rec.warnings && rec.warnings.length ? rec.warnings.join("; ") : "none"}`;
  p.className = rec.warnings && rec.warnings.length ? "small bad" : "small";
}
function useReference() {
  const rec = refRecord(); if (!rec) return status("no hemoglobin reference to use", true);
  pushUndo(); S.active = "hemoglobin";
  setBasis("hemoglobin", rec.hemoglobin.slice(), false, performance.now());
  status("b_H set to the hemoglobin reference (Ctrl+Z undoes)");
}
async function openReference(file) {
  status(`reading ${file.name} ...`);
  let obj;
  try { obj = JSON.parse(await file.text()); } catch (e) { return status(`${file.name} is not JSON: ${e.message}`, true); }
  try {
    S.info.reference = await api("/api/reference", { file: obj, name: file.name });
    showCheck(await api("/api/check", { basis: S.basis, ...runBody() }));
    status(`hemoglobin reference from ${file.name}`);
  } catch (e) { status(e.message, true); }
}

function pushUndo() {
  S.undo.push(JSON.stringify({ basis: S.basis, edit: S.edit }));
  if (S.undo.length > 500) S.undo.shift();
}
function persist() {
  try { localStorage.setItem(storeKey(), JSON.stringify({ basis: S.basis, edit: S.edit, paint: { strokes: S.paint.strokes, radius: brushRadius() } })); } catch (e) { /* private mode */ }
  markSaved();
}
// "saved" when the basis and edit are those of the last save (kept in the session or beside the image)
function sameVec(a, b) { return a && b && a.every((x, i) => Math.abs(x - b[i]) < 1e-9); }
function isSaved() {
  const sv = S.info && S.info.saved;
  if (!sv || !sv.basis) return false;
  const e = editBody(S.edit), se = sv.edit || {};
  const eq = (a, b) => (a == null ? null : a) === (b == null ? null : b);
  return sameVec(unit(S.basis.melanin), sv.basis.melanin) && sameVec(unit(S.basis.hemoglobin), sv.basis.hemoglobin) &&
    ["melanin", "hemoglobin", "shading", "max_gain"].every((k) => Math.abs((e[k] || 0) - (se[k] || 0)) < 1e-12) &&
    eq(e.target, se.target) && (e.target ? true : Math.abs(e.scale - (se.scale || 0)) < 1e-12);
}
function markSaved() {
  const el = $("saved-state"); if (!el || !S.info) return;
  const ok = isSaved();
  el.textContent = ok ? "saved" : "unsaved changes";
  el.className = "small" + (ok ? "" : " unsaved");
}
function showSaved() {
  const sv = S.info.saved;
  $("use-saved").hidden = !(sv && sv.basis);
  $("saved-line").textContent = !sv ? "" : sv.error ? sv.error :
    `saved: ${sv.basis_source} basis${sv.region ? ", region rows " + sv.region[0] + ".." + sv.region[1] + ", cols " + sv.region[2] + ".." + sv.region[3] : ""}, ${sv.saved} (labrig ${sv.labrig_version})` +
    (sv.analysis ? ` in ${sv.analysis}` : sv.sidecar ? ` in ${sv.sidecar}` : "") +
    (sv.save ? `; save ${sv.save} of ${(sv.saves || []).length || sv.save}` : "") +
    (sv.hemoglobin_reference ? "; with the hemoglobin reference" : "");
  const saves = (sv && sv.saves) || [], esc = (t) => String(t).replace(/&/g, "&amp;").replace(/</g, "&lt;");
  $("saves").innerHTML = saves.map((h, i) => `<li data-i="${i}"${i === saves.length - 1 ? ' class="latest"' : ""}>save ${h.save}: ${esc(h.basis_source)} basis` +
    `${h.region_kind === "brush" ? ", painted region" : h.region ? ", region rows " + h.region[0] + ".." + h.region[1] + ", cols " + h.region[2] + ".." + h.region[3] : ""}, ${esc(h.saved)}${i === saves.length - 1 ? " (latest)" : ""}</li>`).join("");
  for (const li of $("saves").querySelectorAll("li")) li.addEventListener("click", () => useSaved(saves[+li.dataset.i]));
  markSaved();
}
async function save() {
  status("saving ...");
  try {
    const r = await api("/api/save", { basis: S.basis, edit: editBody(S.edit), ...runBody() });
    S.info.saved = r; showSaved(); drawScatter();
    status(r.saved_to === "session" ? `saved the ${r.basis_source} basis, region and edit in ${r.session} ${r.analysis}` :
      `saved ${r.basis_file} and ${r.sidecar}; reproduce: ${r.command.join(" ")}`);
  } catch (e) {
    // the lock held elsewhere (409) or a bad file: nothing was saved, the page keeps its state
    status(e.message, true); markSaved();
  }
}
function useSaved(entry) {
  const sv = entry && entry.basis ? entry : S.info.saved; if (!sv || !sv.basis) return;
  pushUndo();
  S.basis = { melanin: sv.basis.melanin, hemoglobin: sv.basis.hemoglobin };
  const e = sv.edit || {};
  S.edit = { scale: e.scale || S.edit.scale, target: e.target || "", melanin: e.melanin || 0, hemoglobin: e.hemoglobin || 0,
    shading: e.shading || 0, max_gain: e.max_gain || 2 };
  syncControls(); persist(); drawScatter();
  const t0 = performance.now(); request("maps", 0, t0); request("edited", 0, t0);
}

// A basis change: the maps (no FFT) and the edited image, requested together; while a handle is dragged both at
// level 1 (0.25 MP), the full level (1 MP) on release.
function setBasis(which, v, dragging, t0) {
  S.basis[which] = v;
  persist();
  drawScatter();
  const level = dragging ? 1 : 0;
  // the maps made here are painted first, and both requests sent once the frame that shows them is out: on two
  // busy cores the server's edit, started at once, held the page's maps and their frame back (put 22 ms and shown
  // 57 ms after the event, against 3 ms and one frame alone); the edited preview comes a frame later. The maps made
  // here take the number before the requests', so the server's answers count as newer. A newer basis before the
  // frame sends its own requests.
  const local = S.dens ? ++S.seq : 0;
  if (!local) { request("maps", level, t0); request("edited", level, t0); return; }
  localMaps(t0, local);
  const key = mapsKey(S.basis);
  afterPaint().then(() => {
    if (mapsKey(S.basis) !== key) return;
    request("maps", level, t0, local);
    request("edited", level, t0);
  });
}
function setEdit(key, value, dragging, t0) {
  S.edit[key] = value;
  syncLabels();
  persist();
  // a JND change is composed here from the parts the server sent with this basis and edit (no request while a
  // slider moves); on release the server's own preview follows and replaces it
  if (JND_KEYS.includes(key) && composeJnd(t0)) { if (!dragging) request("edited", 0, t0); return; }
  request("edited", dragging ? 1 : 0, t0);
}

// ------------------------------------------------------------------ a basis' maps in the page (docs/app.md)
// The maps are c = B^-1 d per pixel of the densities d (GET /api/view?name=density, level 0's skin box, float64),
// shown on each map's 1..99 % range (np.percentile's linear rule) as the server's /api/render makes them: the page
// paints them at once on a basis change, at level 0 even while a handle is dragged; the server's response brings
// the numbers (ranges, mean, sd) and the check, and its pixels are put only if the page has no maps of that basis.
S.dens = null; // { meta, d: Float64Array (n x 3), idx: the skin pixels' indices, blank: the off-skin RGBA words }
S.localMaps = null; // the basis whose maps the page painted last
function mapsKey(basis) { return JSON.stringify([basis.melanin, basis.hemoglobin]); }
function inv3(m) {
  const [a, b, c] = m[0], [d, e, f] = m[1], [g, h, i] = m[2];
  const A = e * i - f * h, B = -(d * i - f * g), C = d * h - e * g, det = a * A + b * B + c * C;
  return [[A / det, -(b * i - c * h) / det, (b * f - c * e) / det], [B / det, (a * i - c * g) / det, -(a * f - c * d) / det],
    [C / det, -(a * h - b * g) / det, (a * e - b * d) / det]];
}
// the k-th smallest of a (reordered in place: a[0..k-1] <= a[k] <= a[k+1..])
function kth(a, k) {
  let l = 0, r = a.length - 1;
  while (r > l) {
    const x = a[(l + r) >> 1]; let i = l, j = r;
    while (i <= j) { while (a[i] < x) i++; while (a[j] > x) j--; if (i <= j) { const t = a[i]; a[i] = a[j]; a[j] = t; i++; j--; } }
    if (k <= j) r = j; else if (k >= i) l = i; else break;
  }
  return a[k];
}
// numpy.percentile(a, q) (its default, linear) of a Float64Array (reordered)
function percentile(a, q) {
  const n = a.length, qq = q / 100, vi = n * qq + (1 + qq * (1 - 1 - 1)) - 1;
  const lo = Math.min(Math.max(Math.floor(vi), 0), n - 1), t = vi - lo;
  const x = kth(a, lo);
  if (lo + 1 >= n || t === 0) return x;
  let y = Infinity; for (let i = lo + 1; i < n; i++) if (a[i] < y) y = a[i];
  const diff = y - x;
  return t >= 0.5 ? y - diff * (1 - t) : x + diff * t;
}
function localMaps(t0, seqGiven) {
  const D = S.dens; if (!D) return false;
  const bm = unit(S.basis.melanin), bh = unit(S.basis.hemoglobin);
  const inv = inv3([[bm[0], bh[0], 1], [bm[1], bh[1], 1], [bm[2], bh[2], 1]]);
  const m = D.meta, d = D.d, idx = D.idx, count = idx.length;
  const seq = seqGiven || ++S.seq;
  S.shown.maps = Math.max(S.shown.maps, seq);
  const ranges = {}, stats = {}, vals = new Float64Array(count), sel = new Float64Array(count);
  ["melanin", "hemoglobin", "shading"].forEach((name, k) => {
    const r0 = inv[k][0], r1 = inv[k][1], r2 = inv[k][2];
    let sum = 0;
    for (let j = 0; j < count; j++) { const q = 3 * idx[j], v = d[q] * r0 + d[q + 1] * r1 + d[q + 2] * r2; vals[j] = v; sum += v; }
    const mean = count ? sum / count : 0;
    let ss = 0; for (let j = 0; j < count; j++) { const e = vals[j] - mean; ss += e * e; }
    sel.set(vals);
    const lo = count ? percentile(sel, 1) : 0, hi = count ? percentile(sel, 99) : 1, span = hi > lo ? hi - lo : 1;
    ranges[name] = [lo, hi]; stats[name] = { mean, std: count ? Math.sqrt(ss / count) : 0 };
    // RGBA as one little-endian word per pixel: off the skin the server's (28, 30, 44)
    const img = new ImageData(m.width, m.height), px = new Uint32Array(img.data.buffer);
    px.set(D.blank);
    for (let j = 0; j < count; j++) {
      let g = (vals[j] - lo) / span; g = g < 0 ? 0 : g > 1 ? 1 : g;
      const c = (g * 255 + 0.5) | 0;
      px[idx[j]] = (0xff000000 | (c << 16) | (c << 8) | c) >>> 0;
    }
    paint(name, { meta: m, img });
  });
  S.localMaps = mapsKey(S.basis);
  showMaps({ ranges, stats });
  const tPut = performance.now();
  S.trace.push(["maps_local", seq, 0, true]);
  afterPaint().then(() => {
    const ms = performance.now() - t0;
    S.latency.push({ ch: "maps_local", level: 0, ms, server: 0 });
    const w = S.paintWaiters.maps_local; S.paintWaiters.maps_local = [];
    for (const fn of w) fn({ ms, level: 0, server: 0, t0, response: 0, put: tPut - t0, send: 0, head: 0, unpacked: 0, ranges, stats });
  });
  return true;
}
async function loadDensity() {
  if (CLASSIC) return;
  try {
    const h = unpack(await api("/api/view?name=density"));
    const on = h.images.on.codes, n = on.length;
    let count = 0; for (let i = 0; i < n; i++) count += on[i] ? 1 : 0;
    const idx = new Int32Array(count), blank = new Uint32Array(n).fill(((0xff << 24) | (44 << 16) | (30 << 8) | 28) >>> 0);
    for (let i = 0, j = 0; i < n; i++) if (on[i]) idx[j++] = i;
    S.dens = { meta: { ...h.images.density.meta, factor: S.info.levels[0].factor }, d: h.images.density.values, idx, blank };
  } catch (e) { S.dens = null; /* the server's maps stay */ }
}

// ------------------------------------------------------------------ a JND change in the page (docs/app.md)
// A JND change multiplies channel k of the JND-free restored change Q by f_k = exp(-(dm b_M + dh b_H + ds 1)_k)
// (dm, dh, ds: the JND settings times the basis' steps), so the preview of any JND setting is A + f W, with
// A = (1 - w) x and W = w Q (labrig.analysis.edit_cache.SkinEditCache.compose_parts). A level-0 edited response
// brings W (and A, the same for every basis, once) as 16-bit codes and B; the steps come from /api/jnd. The
// page then makes a JND change's pixels itself: the same sRGB table as the server's (to_srgb8); within one code
// of the server's preview (tests/app/test_browser.py) and replaced by it on the slider's release.
const JND_KEYS = ["melanin", "hemoglobin", "shading"];
const SRGB8 = (() => {
  const t = new Uint8Array(16384);
  for (let i = 0; i < 16384; i++) { const v = i / 16383; t[i] = Math.round(255 * (v <= 0.0031308 ? 12.92 * v : 1.055 * Math.pow(v, 1 / 2.4) - 0.055)); }
  return t;
})();
S.compose = null; // { key, B, meta, codes, scale, steps }: W of the last level-0 edited response
S.composeA = null; // { meta, codes, scale }: A of level 0
function composeKey(basis, e) { return JSON.stringify([basis.melanin, basis.hemoglobin, e.target && e.target.trim() ? e.target.trim() : e.scale, e.max_gain]); }
function keepCompose(job, h) {
  const w = h.images.compose_w, a = h.images.compose_a;
  if (a) S.composeA = { meta: a.meta, codes: a.codes, scale: a.meta.scale };
  const key = composeKey(job.basis, job.edit);
  const old = S.compose && S.compose.key === key ? S.compose.steps : null;
  const c = S.compose = { key, B: h.compose.B, meta: w.meta, codes: w.codes, scale: w.meta.scale, steps: old };
  if (!old) {
    c.asked = api("/api/jnd", { basis: job.basis, level: 0 }).then((r) => { c.steps = r.steps; }).catch(() => { /* the server's previews stay */ });
  }
}
function composeReady() {
  const c = S.compose, a = S.composeA;
  return !!(c && c.steps && a && a.meta.width === c.meta.width && a.meta.height === c.meta.height && c.key === composeKey(S.basis, S.edit));
}
function composeJnd(t0) {
  if (!composeReady()) return false;
  const c = S.compose, e = S.edit, st = c.steps, B = c.B;
  const d = (k) => e[k] * (e[k] >= 0 ? st[k] : st[k + "_down"]);
  const dm = d("melanin"), dh = d("hemoglobin"), ds = d("shading");
  const f = [0, 1, 2].map((k) => Math.exp(-(dm * B[k][0] + dh * B[k][1] + ds * B[k][2])) * c.scale * 16383);
  const A = S.composeA.codes, sa = S.composeA.scale * 16383, W = c.codes, n = c.meta.width * c.meta.height;
  const img = new ImageData(c.meta.width, c.meta.height), px = img.data;
  for (let i = 0, j = 0, q = 0; i < n; i++, j += 4, q += 3) {
    for (let k = 0; k < 3; k++) {
      const v = A[q + k] * sa + f[k] * W[q + k] + 0.5; // the server's index: linear * 16383 + 0.5, clipped
      px[j + k] = SRGB8[v < 0 ? 0 : v > 16383 ? 16383 : v | 0];
    }
    px[j + 3] = 255;
  }
  const seq = ++S.seq;
  S.shown.edited = Math.max(S.shown.edited, seq); // an older response in flight must not paint over these pixels
  paint("edited", { meta: c.meta, img });
  const tPut = performance.now();
  S.trace.push(["composed", seq, 0, true]);
  afterPaint().then(() => {
    const ms = performance.now() - t0;
    S.latency.push({ ch: "composed", level: 0, ms, server: 0 });
    $("timing").textContent = `last composed JND paint: ${ms.toFixed(0)} ms input to pixels (no request)`;
    const w = S.paintWaiters.composed; S.paintWaiters.composed = [];
    for (const fn of w) fn({ ms, level: 0, server: 0, t0, response: 0, put: tPut - t0, send: 0, head: 0, unpacked: 0 });
  });
  return true;
}

function syncLabels() {
  $("scale-val").textContent = S.edit.scale.toFixed(3);
  for (const k of ["melanin", "hemoglobin", "shading"]) $(k + "-val").textContent = S.edit[k].toFixed(1);
  $("max_gain-val").textContent = S.edit.max_gain.toFixed(1);
}
function syncControls() {
  $("scale").value = Math.log(S.edit.scale);
  for (const k of ["melanin", "hemoglobin", "shading", "max_gain"]) $(k).value = S.edit[k];
  $("target").value = S.edit.target || "";
  syncLabels();
}

function initScatter() {
  const c = $("scatter");
  let drag = null;
  const at = (ev) => { const { cx, cy, R } = scatterGeom(); const r = c.getBoundingClientRect(); return [(ev.clientX - r.left - cx) / R, -(ev.clientY - r.top - cy) / R]; };
  c.addEventListener("pointerdown", (ev) => {
    const p = at(ev);
    let best = null, bd = 1e9;
    for (const k of ["melanin", "hemoglobin"]) { const q = planeFromVec(S.basis[k]); const d = Math.hypot(q[0] - p[0], q[1] - p[1]); if (d < bd) { bd = d; best = k; } }
    if (bd > 0.12) return;
    pushUndo(); S.active = best; drag = best; c.setPointerCapture(ev.pointerId);
  });
  c.addEventListener("pointermove", (ev) => { if (drag) { const p = at(ev); setBasis(drag, vecFromPlane(p[0], p[1]), true, performance.now()); } });
  c.addEventListener("pointerup", (ev) => { if (drag) { const p = at(ev); setBasis(drag, vecFromPlane(p[0], p[1]), false, performance.now()); drag = null; } });
}

function nudge(dx, dy) {
  pushUndo();
  const [p1, p2] = planeFromVec(S.basis[S.active]);
  setBasis(S.active, vecFromPlane(p1 + dx, p2 + dy), false, performance.now());
}
function undo() {
  const s = S.undo.pop();
  if (!s) { status("nothing to undo"); return; }
  const o = JSON.parse(s); S.basis = o.basis; S.edit = o.edit; syncControls(); persist();
  drawScatter(); const t0 = performance.now(); request("maps", 0, t0); request("edited", 0, t0);
}

function initKeys() {
  document.addEventListener("keydown", (ev) => {
    if (ev.target.tagName === "INPUT" && ev.target.type !== "range") return;
    const step = ev.shiftKey ? 0.02 : 0.002;
    if ((ev.ctrlKey || ev.metaKey) && ev.key === "z") { undo(); ev.preventDefault(); return; }
    if ((ev.ctrlKey || ev.metaKey) && ev.key === "s") { save(); ev.preventDefault(); return; }
    if (ev.target.type === "range") return;
    const k = ev.key;
    if (k === "m" || k === "M") S.active = "melanin", drawScatter();
    else if (k === "h" || k === "H") S.active = "hemoglobin", drawScatter();
    else if (k === "u") undo();
    else if (k === "r") toggleRegion();
    else if (k === "b") toggleBrush();
    else if (k === "[") stepRegion(-1);
    else if (k === "]") stepRegion(1);
    else if (k === "Enter" && S.brushMode && S.paint.strokes.length) runBrush();
    else if (k === "ArrowLeft") nudge(-step, 0);
    else if (k === "ArrowRight") nudge(step, 0);
    else if (k === "ArrowUp") nudge(0, step);
    else if (k === "ArrowDown") nudge(0, -step);
    else return;
    ev.preventDefault();
  });
}

function initSliders() {
  const bind = (id, conv) => {
    const el = $(id);
    el.addEventListener("pointerdown", pushUndo);
    el.addEventListener("keydown", pushUndo);
    el.addEventListener("input", () => setEdit(id, conv(+el.value), true, performance.now()));
    el.addEventListener("change", () => setEdit(id, conv(+el.value), false, performance.now()));
  };
  bind("scale", (x) => Math.exp(x));
  for (const k of ["melanin", "hemoglobin", "shading", "max_gain"]) bind(k, (x) => x);
  $("target").addEventListener("change", () => { pushUndo(); setEdit("target", $("target").value, false, performance.now()); });
}

// ------------------------------------------------------------------ shared zoom and pan, region drawing
function applyView() {
  for (const c of document.querySelectorAll(".vp canvas, .vp svg")) c.style.transform = `translate(${S.view.tx}px, ${S.view.ty}px) scale(${S.view.s})`;
}
function toggleRegion() {
  S.regionMode = !S.regionMode; $("region-mode").textContent = "Region: " + (S.regionMode ? "draw" : "off");
  if (S.regionMode && S.brushMode) toggleBrush();
}
function toggleBrush() {
  S.brushMode = !S.brushMode; $("brush-mode").textContent = "Brush: " + (S.brushMode ? "paint" : "off");
  if (S.brushMode && S.regionMode) toggleRegion();
  syncBrushButtons();
}
function syncBrushButtons() { $("brush-run").disabled = $("brush-clear").disabled = !S.paint.strokes.length; }
function brushRadius() { const r = +$("brush-size").value; return Number.isFinite(r) && r >= 1 ? Math.min(r, 400) : 12; }

// The overlay on every view (SVG in full-resolution image coordinates, x = column, y = row): the selected
// run's region (a rectangle, or its painted strokes) and the strokes being painted.
// (the SVG namespace from the page's own overlay elements, which the HTML parser put in it)
const SVGNS = document.querySelector("svg.overlay").namespaceURI;
function svgEl(tag, attrs) { const e = document.createElementNS(SVGNS, tag); for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v); return e; }
function strokeEls(brush, colour, opacity) {
  return brush.strokes.map((st) => st.length === 1
    ? svgEl("circle", { cx: st[0][1], cy: st[0][0], r: brush.radius, fill: colour, "fill-opacity": opacity })
    : svgEl("polyline", { points: st.map((p) => p[1] + "," + p[0]).join(" "), fill: "none", stroke: colour, "stroke-opacity": opacity,
      "stroke-width": 2 * brush.radius, "stroke-linecap": "round", "stroke-linejoin": "round" }));
}
function drawOverlay() {
  const k = S.info.width / S.dims.w, run = currentRun();
  for (const svg of document.querySelectorAll(".vp svg.overlay")) {
    svg.setAttribute("viewBox", `0 0 ${S.dims.w * k} ${S.dims.h * k}`);
    svg.style.width = S.dims.w + "px"; svg.style.height = S.dims.h + "px";
    svg.replaceChildren();
    if (run && run.brush) for (const e of strokeEls(run.brush, "#4dd0e1", 0.3)) svg.appendChild(e);
    else if (run && run.region && run.kind !== "auto") {
      const [r0, r1, c0, c1] = run.region;
      svg.appendChild(svgEl("rect", { x: c0, y: r0, width: c1 - c0, height: r1 - r0, fill: "none", stroke: "#4dd0e1", "stroke-width": 1.5 * k, "stroke-dasharray": `${4 * k} ${3 * k}` }));
    }
    const cur = S.paint.cur ? [...S.paint.strokes, S.paint.cur] : S.paint.strokes;
    if (cur.length) for (const e of strokeEls({ radius: brushRadius(), strokes: cur }, "#ffeb3b", 0.45)) svg.appendChild(e);
  }
}
// The region history's undo / redo: the previous or next run, with its vectors on the handles (one undo step).
function stepRegion(d) {
  const n = allRuns().length, i = currentIndex() + d;
  if (i < 0 || i >= n) return status(d < 0 ? "the first region of the history" : "the latest region of the history");
  selectRun(i, true);
}
function selectRun(i, useVectors) {
  const runs = allRuns();
  S.current = i === runs.length - 1 ? null : i;
  const r = runs[i];
  showRuns(); drawOverlay();
  if (useVectors && r.melanin) { pushUndo(); S.basis = { melanin: r.melanin, hemoglobin: r.hemoglobin }; setBasis("melanin", r.melanin, false, performance.now()); }
  else { drawScatter(); request("maps", 0, performance.now()); }
  status(`region ${i + 1} of ${runs.length}: ${runText(r).replace(/&deg;/g, "\u00b0")}`);
}
function initViews() {
  for (const vp of document.querySelectorAll(".vp")) {
    let start = null, rect = null;
    vp.addEventListener("wheel", (ev) => {
      ev.preventDefault();
      const r = vp.getBoundingClientRect(), mx = ev.clientX - r.left, my = ev.clientY - r.top;
      const k = Math.exp(-ev.deltaY * 0.0015);
      S.view.tx = mx - (mx - S.view.tx) * k; S.view.ty = my - (my - S.view.ty) * k; S.view.s *= k; applyView();
    }, { passive: false });
    vp.addEventListener("pointerdown", (ev) => {
      const r = vp.getBoundingClientRect();
      start = { x: ev.clientX - r.left, y: ev.clientY - r.top, tx: S.view.tx, ty: S.view.ty };
      try { vp.setPointerCapture(ev.pointerId); } catch (e) { /* a synthetic pointer */ }
      if (S.regionMode) { rect = document.createElement("div"); rect.className = "rect"; vp.appendChild(rect); }
      else if (S.brushMode) { S.paint.cur = [toImageF(start.x, start.y)]; drawOverlay(); }
    });
    vp.addEventListener("pointermove", (ev) => {
      if (!start) return;
      const r = vp.getBoundingClientRect(), x = ev.clientX - r.left, y = ev.clientY - r.top;
      if (rect) Object.assign(rect.style, { left: Math.min(x, start.x) + "px", top: Math.min(y, start.y) + "px", width: Math.abs(x - start.x) + "px", height: Math.abs(y - start.y) + "px" });
      else if (S.paint.cur) {
        const p = toImageF(x, y), q = S.paint.cur[S.paint.cur.length - 1];
        // a point each quarter radius (at least half a pixel): the polyline the server paints, short enough to send
        if (Math.hypot(p[0] - q[0], p[1] - q[1]) >= Math.max(0.5, brushRadius() / 4)) { S.paint.cur.push(p); drawOverlay(); }
      } else { S.view.tx = start.tx + x - start.x; S.view.ty = start.ty + y - start.y; applyView(); }
    });
    vp.addEventListener("pointerup", (ev) => {
      if (!start) return;
      const r = vp.getBoundingClientRect(), x = ev.clientX - r.left, y = ev.clientY - r.top;
      if (rect) { rect.remove(); rect = null; runRegion(toImage(start.x, start.y), toImage(x, y)); }
      else if (S.paint.cur) {
        const p = toImageF(x, y), q = S.paint.cur[S.paint.cur.length - 1];
        if (Math.hypot(p[0] - q[0], p[1] - q[1]) >= 0.5) S.paint.cur.push(p);
        S.paint.strokes.push(S.paint.cur); S.paint.cur = null; syncBrushButtons(); drawOverlay(); persist();
      }
      start = null;
    });
  }
}
// viewport pixel -> full-resolution image pixel (row, column); toImageF: continuous (pixel (i, j) spans
// rows i..i+1 and columns j..j+1), two decimals, as the brush's strokes are sent
function toImage(x, y) { const [r, c] = toImageF(x, y); return [Math.round(r), Math.round(c)]; }
function toImageF(x, y) {
  const px = (x - S.view.tx) / S.view.s, py = (y - S.view.ty) / S.view.s;
  const k = S.info.width / S.dims.w, r2 = (v) => Math.round(v * 100) / 100;
  return [r2(py * k), r2(px * k)];
}
// ICA on the painted strokes (the skin's core inside them, labrig.region_mask); the run joins the history
async function runBrush() {
  if (!S.paint.strokes.length) return status("paint a region first (Brush: paint, then drag on a view)", true);
  const brush = { radius: brushRadius(), strokes: S.paint.strokes };
  status(`ICA on ${brush.strokes.length} painted stroke(s), radius ${brush.radius} px ...`);
  S.lastRegion = regionRequest({ brush }, () => { S.paint.strokes = []; syncBrushButtons(); persist(); });
  return S.lastRegion;
}
async function regionRequest(body, done) {
  try {
    const r = await api("/api/region", body);
    S.info.runs = r.runs; S.current = null; if (done) done();
    showRuns(); drawOverlay(); drawScatter();
    status(`ICA: score ${r.run.score_deg == null ? "-" : r.run.score_deg.toFixed(3) + " deg"}; ${r.run.reason}`);
    request("maps", 0, performance.now());
  } catch (e) { status(e.message, true); }
}
async function runRegion(a, b) {
  S.lastRegion = runRegion1(a, b);
  return S.lastRegion;
}
async function runRegion1(a, b) {
  const clamp = (v, hi) => Math.max(0, Math.min(hi, v));
  const reg = [clamp(Math.min(a[0], b[0]), S.info.height), clamp(Math.max(a[0], b[0]), S.info.height),
    clamp(Math.min(a[1], b[1]), S.info.width), clamp(Math.max(a[1], b[1]), S.info.width)];
  status(`ICA on rows ${reg[0]}..${reg[1]}, columns ${reg[2]}..${reg[3]} ...`);
  return regionRequest({ region: reg });
}
// The region history: the runs an earlier save kept (not run again in this opening) first, then this opening's.
function runText(r) {
  const where = r.brush ? `painted (${r.brush.strokes.length} stroke${r.brush.strokes.length === 1 ? "" : "s"}, radius ${r.brush.radius} px, ${r.pixels} px) in rows ${r.region[0]}..${r.region[1]}, cols ${r.region[2]}..${r.region[3]}`
    : r.region ? "rows " + r.region[0] + ".." + r.region[1] + ", cols " + r.region[2] + ".." + r.region[3] : "automatic region";
  return `${where}: score ${r.score_deg == null ? "-" : r.score_deg.toFixed(3) + "&deg;"}, ${r.physical == null ? "no estimate" : r.physical ? "physical" : "unphysical"} (${String(r.time).replace(/</g, "&lt;")})`;
}
function showRuns() {
  const saved = S.info.saved_runs || [], cur = currentIndex();
  $("runs").innerHTML = saved.map((r, i) => `<li class="saved${i === cur ? " current" : ""}" data-s="${i}" title="kept by the saved decision">saved: ${runText(r)}</li>`).join("") +
    S.info.runs.map((r, i) => `<li data-i="${i}"${saved.length + i === cur ? ' class="current"' : ""}>${runText(r)}</li>`).join("");
  for (const li of $("runs").querySelectorAll("li")) li.addEventListener("click", () => {
    selectRun(li.dataset.s !== undefined ? +li.dataset.s : saved.length + +li.dataset.i, true);
  });
  const n = allRuns().length;
  $("region-pos").innerHTML = `region ${cur + 1} of ${n}${cur === n - 1 ? " (latest)" : ""}: ${runText(allRuns()[cur])}`;
  $("region-prev").disabled = cur <= 0; $("region-next").disabled = cur >= n - 1;
}

// ------------------------------------------------------------------ start
async function loadStatic(name) { const h = unpack(await api("/api/view?name=" + name)); paint(name, h.images[name]); }
function initCanvases() {
  // outside the skin the edit is the input (weight 0), and the maps are blank
  const e = canvasOf("edited"); sizeCanvas(e); e.getContext("2d").drawImage(canvasOf("diffuse"), 0, 0);
  for (const k of ["melanin", "hemoglobin", "shading"]) {
    const c = canvasOf(k); sizeCanvas(c); const g = c.getContext("2d"); g.fillStyle = "rgb(28,30,44)"; g.fillRect(0, 0, c.width, c.height);
  }
}

async function main() {
  status("loading ...");
  S.info = await api("/api/info");
  const I = S.info;
  $("file").textContent = `${I.path} (${I.width}x${I.height}, ${I.encoding}, ${I.pixel_mm} mm/px; source PSF ${I.source_psf})`;
  $("convention").textContent = "Convention: " + I.convention + ".";
  $("describe").innerHTML = I.describe.map((d) => `<li>${d.replace(/&/g, "&amp;").replace(/</g, "&lt;")}</li>`).join("");
  const vp = document.querySelector(".vp"), L0 = I.levels[0];
  const fit = Math.min(vp.clientWidth / L0.width, vp.clientHeight / L0.height);
  S.dims = { w: L0.width * fit, h: L0.height * fit };
  // the token moved into the cookie with this page: keep it out of the address bar (and of screenshots)
  const q0 = new URLSearchParams(location.search);
  if (q0.has("token")) { q0.delete("token"); history.replaceState(null, "", location.pathname + (q0.toString() ? "?" + q0 : "")); }
  // the start: what this tab left (local storage), else what was saved for this input, else the policy's basis
  S.basis = { melanin: I.policy.melanin, hemoglobin: I.policy.hemoglobin };
  S.start = "policy";
  if (I.saved && I.saved.basis) {
    S.basis = { melanin: I.saved.basis.melanin, hemoglobin: I.saved.basis.hemoglobin };
    const e = I.saved.edit || {};
    S.edit = Object.assign(S.edit, { scale: e.scale || S.edit.scale, target: e.target || "", melanin: e.melanin || 0,
      hemoglobin: e.hemoglobin || 0, shading: e.shading || 0, max_gain: e.max_gain || 2 });
    S.start = "saved";
  }
  try { const o = JSON.parse(localStorage.getItem(storeKey()) || "null"); if (o && o.basis) { S.basis = o.basis; S.edit = Object.assign(S.edit, o.edit); S.start = "local"; }
    if (o && o.paint && Array.isArray(o.paint.strokes)) { S.paint.strokes = o.paint.strokes; $("brush-size").value = o.paint.radius || 12; } /* strokes painted and not yet run */ } catch (e) { /* none */ }
  syncControls(); showRuns(); showSaved(); showReference(); syncBrushButtons(); initScatter(); initKeys(); initSliders(); initViews(); applyView();
  $("undo").onclick = undo;
  $("region-mode").onclick = toggleRegion;
  $("brush-mode").onclick = toggleBrush;
  $("brush-run").onclick = runBrush;
  $("brush-clear").onclick = () => { S.paint.strokes = []; syncBrushButtons(); drawOverlay(); persist(); };
  $("brush-size").addEventListener("input", () => { drawOverlay(); persist(); });
  $("region-prev").onclick = () => stepRegion(-1);
  $("region-next").onclick = () => stepRegion(1);
  $("use-ica").onclick = () => { const r = currentRun(); if (!r.melanin) return status("the latest ICA run gave no estimate", true); pushUndo(); S.basis = { melanin: r.melanin, hemoglobin: r.hemoglobin }; setBasis("melanin", r.melanin, false, performance.now()); };
  $("use-default").onclick = () => { pushUndo(); S.basis = { melanin: I.default.melanin, hemoglobin: I.default.hemoglobin }; setBasis("melanin", I.default.melanin, false, performance.now()); };
  $("save").onclick = save;
  $("use-reference").onclick = useReference;
  $("open-reference").addEventListener("change", (ev) => { const f = ev.target.files[0]; if (f) openReference(f); ev.target.value = ""; });
  $("use-saved").onclick = useSaved;
  $("save-basis").onclick = async () => { try { const r = await api("/api/save-basis", { basis: S.basis }); status("saved " + r.basis); } catch (e) { status(e.message, true); } };
  $("export").onclick = async () => {
    status("exporting at full resolution ...");
    try { const r = await api("/api/export", { basis: S.basis, edit: editBody(S.edit), name: $("export-name").value, ...runBody() }); status(`wrote ${r.output} (${r.seconds.toFixed(1)} s); reproduce: ${r.command.join(" ")}`); } catch (e) { status(e.message, true); }
  };
  await Promise.all([loadStatic("diffuse"), loadStatic("skin"), loadDensity()]);
  initCanvases(); drawOverlay();
  const t0 = performance.now();
  const p = Promise.all([waitPaint("maps", 0), waitPaint("edited", 0)]);
  request("maps", 0, t0); request("edited", 0, t0);
  await p;
  document.body.dataset.ready = "1";
  const q = q0;
  if (q.get("bench")) await bench(+q.get("bench"));
}

// ------------------------------------------------------------------ latency bench (bench/app_latency.py)
// Each change goes through the same handlers a person's input does (a synthetic event on the slider, the
// scatter's own setBasis); the time is from the event to the frame after the new pixels were put.
async function bench(n) {
  const out = { basis_maps: [], basis_maps_server: [], basis_drag_maps_server: [], basis_edited: [], jnd: [], jnd_exact: [], jnd_composed: [], compose_wait: [], scale_drag: [],
    scale_drag_steady: [], scale_release: [], basis_drag_maps: [], basis_drag_edited: [], parts: {} };
  const part = (k, r) => { (out.parts[k] = out.parts[k] || []).push([r.server, r.response, r.put, r.ms, r.send, r.head, r.unpacked]); return r.ms; };
  const fire = (el, type) => el.dispatchEvent(new Event(type));
  // every setting differs from all before it, so no change is served from the preview cache
  for (let i = 0; i < n; i++) {
    const [p1, p2] = planeFromVec(S.basis.melanin), d = (i % 2 ? -1 : 1) * 0.002 * (i + 1);
    const first = (level) => (S.dens ? waitPaint("maps_local", 0) : waitPaint("maps", level)); // CLASSIC: the server's
    let w = [first(0), waitPaint("maps", 0), waitPaint("edited", 0)];
    setBasis("melanin", vecFromPlane(p1 + d, p2), false, performance.now());
    const [a0, a, b] = await Promise.all(w);
    out.basis_maps.push(part("basis_maps", a0)); out.basis_maps_server.push(part("basis_maps_server", a));
    out.basis_edited.push(part("basis_edited", b));
    // a JND slider's release: composed in the page once the parts for this basis are in (the /api/jnd steps are
    // asked for when the basis' preview arrives; the wait for them is recorded), then the server's preview
    const tw = performance.now(); if (!CLASSIC) await composeSettled(); out.compose_wait.push(performance.now() - tw);
    const composed = composeReady(); out.jnd_composed.push(composed);
    const jel = $("hemoglobin"); jel.value = (0.1 * (i + 1)).toFixed(1);
    const we = waitPaint("edited", 0), wc = composed ? waitPaint("composed", 0) : we;
    fire(jel, "change");
    const [rc, re] = await Promise.all([wc, we]);
    out.jnd.push(part("jnd", rc)); out.jnd_exact.push(part("jnd_exact", re));
    const sel = $("scale"); sel.value = (Math.log(2) + 0.01 * (i + 1)).toFixed(4);
    w = waitPaint("edited", 1); fire(sel, "input"); out.scale_drag.push(part("scale_drag", await w));
    // a further step of the same drag: the 0.25 MP level has this basis already (a drag's steady state)
    sel.value = (Math.log(2) + 0.01 * (i + 1) + 0.005).toFixed(4);
    w = waitPaint("edited", 1); fire(sel, "input"); out.scale_drag_steady.push(part("scale_drag_steady", await w));
    sel.value = (Math.log(2) - 0.01 * (i + 1)).toFixed(4);
    w = waitPaint("edited", 0); fire(sel, "change"); out.scale_release.push(part("scale_release", await w));
    // a step of a handle's drag: the maps and the edited preview at 0.25 MP (the next round's nudge releases it)
    const [q1, q2] = planeFromVec(S.basis.melanin);
    w = [first(1), waitPaint("maps", 1), waitPaint("edited", 1)];
    setBasis("melanin", vecFromPlane(q1, q2 + (i % 2 ? -1 : 1) * 0.001 * (i + 1)), true, performance.now());
    const [dm0, dm, de] = await Promise.all(w);
    out.basis_drag_maps.push(part("basis_drag_maps", dm0)); out.basis_drag_maps_server.push(part("basis_drag_maps_server", dm));
    out.basis_drag_edited.push(part("basis_drag_edited", de));
  }
  out.levels = S.info.levels;
  // the wait for a frame with nothing new to paint (the floor under every row's last part)
  out.idle_frame = [];
  for (let i = 0; i < 20; i++) { const t = performance.now(); await afterPaint(); out.idle_frame.push(performance.now() - t); }
  out.checks = await selfChecks();
  await api("/api/bench", out);
  document.body.dataset.bench = "done";
}

// Until the parts of a JND change for the current basis and edit are in (at most ``ms``).
async function composeSettled(ms = 3000) {
  const t = performance.now();
  while (!composeReady() && performance.now() - t < ms) {
    const asked = S.compose && S.compose.asked;
    await Promise.race([asked || Promise.resolve(), new Promise((r) => setTimeout(r, 10))]);
    if (!asked) await new Promise((r) => setTimeout(r, 10));
  }
}

// What a person does besides dragging, through the same listeners: a keyboard nudge, undo, a region drawn.
async function selfChecks() {
  const key = (k, o) => document.dispatchEvent(new KeyboardEvent("keydown", Object.assign({ key: k, bubbles: true }, o || {})));
  const before = JSON.stringify(S.basis.hemoglobin);
  key("h"); key("ArrowRight");
  const nudged = JSON.stringify(S.basis.hemoglobin) !== before;
  key("z", { ctrlKey: true });
  const undone = JSON.stringify(S.basis.hemoglobin) === before;
  const runs = S.info.runs.length;
  toggleRegion();
  const vp = document.querySelector(".vp"), r = vp.getBoundingClientRect(), k = S.info.width / S.dims.w;
  const at = (row, col) => ({ clientX: r.left + S.view.tx + (col / k) * S.view.s, clientY: r.top + S.view.ty + (row / k) * S.view.s, bubbles: true, pointerId: 1 });
  const [r0, r1, c0, c1] = [Math.round(0.13 * S.info.height), Math.round(0.36 * S.info.height), Math.round(0.34 * S.info.width), Math.round(0.53 * S.info.width)];
  vp.dispatchEvent(new PointerEvent("pointerdown", at(r0, c0)));
  vp.dispatchEvent(new PointerEvent("pointermove", at(r1, c1)));
  vp.dispatchEvent(new PointerEvent("pointerup", at(r1, c1)));
  await S.lastRegion;
  toggleRegion();
  const last = S.info.runs[S.info.runs.length - 1];
  return { nudged, undone, runs_before: runs, runs_after: S.info.runs.length, region: last.region, asked: [r0, r1, c0, c1] };
}

main().catch((e) => status(e.message, true));
