// The visit page: control of the rig (lease, home, run), the live view (a 3-D foot on the gimbals
// with its two axes, strip charts of the joint angles against the ROM) and the protocol designer
// with its plan previewed as it is edited.
import * as THREE from 'three';
import {OrbitControls} from 'three/addons/OrbitControls.js';
import {post, bus, tab, state} from '/static/console.js';

const V = JSON.parse(document.getElementById('visit-data').textContent);
const $ = (id) => document.getElementById(id);
let planId = V.plan_id;

// ---------------------------------------------------------------- 3-D: frame A, X anterior, Y up, Z lateral
const canvas = $('foot3d');
const renderer = new THREE.WebGLRenderer({canvas, antialias: false, preserveDrawingBuffer: true});   // (software GL here: no MSAA)
renderer.setPixelRatio(1);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xf4f6f8);
const camera = new THREE.PerspectiveCamera(40, canvas.width / canvas.height, 0.01, 10);
camera.position.set(0.42, 0.34, 0.6);
const orbit = new OrbitControls(camera, canvas);
orbit.target.set(0.02, 0.06, 0);
orbit.update();
scene.add(new THREE.HemisphereLight(0xffffff, 0x8899aa, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(1, 2, 1.5);
scene.add(sun);
const mat = (c, o = {}) => new THREE.MeshStandardMaterial({color: c, roughness: 0.6, metalness: 0.1, ...o});

const base = new THREE.Mesh(new THREE.BoxGeometry(0.5, 0.02, 0.5), mat(0x9aa5b1));
base.position.y = -0.2;
scene.add(base);
for (const z of [-0.2, 0.2]) {            // the posts that carry the outer gimbal's pivots (about Z)
  const post_ = new THREE.Mesh(new THREE.BoxGeometry(0.03, 0.2, 0.03), mat(0x9aa5b1));
  post_.position.set(0, -0.1, z);
  scene.add(post_);
}
const outer = new THREE.Group();           // ψ about Z
scene.add(outer);
const outerRing = new THREE.Mesh(new THREE.TorusGeometry(0.19, 0.008, 12, 96), mat(0x3b82f6));
outerRing.rotation.x = Math.PI / 2;        // horizontal ring
outer.add(outerRing);
const inner = new THREE.Group();           // θ about X, inside the outer gimbal
outer.add(inner);
const innerRing = new THREE.Mesh(new THREE.TorusGeometry(0.165, 0.008, 12, 96), mat(0x10b981));
innerRing.rotation.x = Math.PI / 2;
inner.add(innerRing);
for (const x of [-0.18, 0.18]) {           // the inner gimbal's pivots on the outer ring
  const pin = new THREE.Mesh(new THREE.CylinderGeometry(0.008, 0.008, 0.04), mat(0x374151));
  pin.rotation.z = Math.PI / 2;
  pin.position.x = x;
  outer.add(pin);
}
const platform = new THREE.Group();        // φ about Y (passive yaw), carries the foot
inner.add(platform);
const plate = new THREE.Mesh(new THREE.CylinderGeometry(0.14, 0.14, 0.012, 48), mat(0xd1d5db));
plate.position.y = -0.006;
platform.add(plate);
// the foot: sole, heel, forefoot and the top of the foot, in flesh tone (right foot: toes to +X)
const skin = mat(0xe8b896, {roughness: 0.8});
const sole = new THREE.Mesh(new THREE.BoxGeometry(0.24, 0.025, 0.085), skin);
sole.position.set(0.02, 0.0125, 0);
platform.add(sole);
const heel = new THREE.Mesh(new THREE.SphereGeometry(0.045, 24, 16), skin);
heel.scale.set(1, 0.9, 0.85);
heel.position.set(-0.075, 0.04, 0);
platform.add(heel);
const fore = new THREE.Mesh(new THREE.CapsuleGeometry(0.035, 0.12, 8, 16), skin);
fore.rotation.z = Math.PI / 2 - 0.25;
fore.position.set(0.04, 0.04, 0);
fore.scale.set(1, 1, 1.25);
platform.add(fore);
const toes = new THREE.Mesh(new THREE.SphereGeometry(0.042, 24, 16), skin);
toes.scale.set(0.8, 0.45, 1.1);
toes.position.set(0.125, 0.022, 0);
platform.add(toes);
for (const [len, y] of [[0.06, 0.035]]) {
  const strap = new THREE.Mesh(new THREE.BoxGeometry(0.035, 0.075, 0.1), mat(0x1f2937, {transparent: true, opacity: 0.75}));
  strap.position.set(0.035, y, 0);
  platform.add(strap);
}
// the shank stays fixed (frame A): the ankle at (−0.06, 0.09, 0)
const ANKLE = new THREE.Vector3(-0.06, 0.09, 0);
const shank = new THREE.Mesh(new THREE.CylinderGeometry(0.03, 0.036, 0.3, 24), mat(0xe8b896, {transparent: true, opacity: 0.55}));
shank.position.set(ANKLE.x, ANKLE.y + 0.16, 0);
scene.add(shank);

function axisLine(color) {                 // a rod with an arrow head: lines are one pixel wide in WebGL
  const m = new THREE.MeshStandardMaterial({color, emissive: color, emissiveIntensity: 0.35});
  const line = new THREE.Mesh(new THREE.CylinderGeometry(0.004, 0.004, 1, 10), m);
  const tip = new THREE.Mesh(new THREE.ConeGeometry(0.012, 0.035, 14), m);
  scene.add(line, tip);
  return {line, tip, color};
}
const ttjLine = axisLine(0xdc2626), stjLine = axisLine(0x7c3aed);
function setAxis(a, origin, dir, len = 0.24) {
  const d = dir.clone().normalize();
  const up = new THREE.Vector3(0, 1, 0);
  a.line.position.copy(origin);
  a.line.scale.set(1, 2 * len, 1);
  a.line.quaternion.setFromUnitVectors(up, d);
  a.tip.position.copy(origin.clone().addScaledVector(d, len));
  a.tip.quaternion.setFromUnitVectors(up, d);
}
const hasModel = !!(V.model && !V.model.error);   // (three.js hides an object only for visible === false)
const T = hasModel ? new THREE.Vector3(...V.model.ttj) : new THREE.Vector3(0, 0, 1);
const S0 = hasModel ? new THREE.Vector3(...V.model.stj) : new THREE.Vector3(1, 0.7, 0.3);
const sDF = hasModel ? V.model.signs[0] : 1;
ttjLine.line.visible = ttjLine.tip.visible = stjLine.line.visible = stjLine.tip.visible = hasModel;
const STJ_AT = new THREE.Vector3(-0.075, 0.055, 0);
function pose(psi, theta, phi, df) {
  const r = Math.PI / 180;
  outer.rotation.set(0, 0, psi * r);
  inner.rotation.set(theta * r, 0, 0);
  platform.rotation.set(0, phi * r, 0);
  if (hasModel) {
    setAxis(ttjLine, ANKLE, T);
    // the STJ turns with the talus: its neutral direction rotated about the TTJ by alpha
    const alpha = (df ?? 0) * sDF * r;
    const q = new THREE.Quaternion().setFromAxisAngle(T.clone().normalize(), alpha);
    const at = STJ_AT.clone().sub(ANKLE).applyQuaternion(q).add(ANKLE);
    setAxis(stjLine, at, S0.clone().applyQuaternion(q));
  }
  renderer.render(scene, camera);
}
pose(0, 0, 0, 0);
orbit.addEventListener('change', () => renderer.render(scene, camera));

// ---------------------------------------------------------------- strip charts (last 20 s)
const WINDOW_S = 20;
const rows = {t: [], df: [], inv: [], psi: [], theta: []};
const ROM = V.rom || {df: NaN, pf: NaN, inv: NaN, ev: NaN};   // no ROM in the record: no limit lines
function chart(el, label, up, down, upName, downName) {
  const opts = {width: 520, height: 170, title: label, legend: {show: true, live: false},
    scales: {x: {time: false}, y: Number.isFinite(up) ? {range: [-(down + 5), up + 5]} : {}},
    axes: [{label: 's'}, {label: 'deg'}],
    series: [{label: 't'}, {label: label.split(' ')[0], stroke: '#2563eb', width: 2},
             {label: `${upName} ${up}°`, stroke: '#dc2626', dash: [6, 4], width: 1.5},
             {label: `${downName} ${down}°`, stroke: '#dc2626', dash: [6, 4], width: 1.5}]};
  return new uPlot(opts, [[0], [null], [up], [-down]], el);
}
const cDF = chart($('chart-df'), 'DF (+) / PF (−) about the TTJ', ROM.df, ROM.pf, 'DF limit', 'PF limit');
const cIN = chart($('chart-inv'), 'INV (+) / EV (−) about the STJ', ROM.inv, ROM.ev, 'INV limit', 'EV limit');
function redraw() {
  const n = rows.t.length;
  const up = (v) => Array(n).fill(v);
  cDF.setData([rows.t, rows.df, up(ROM.df), up(-ROM.pf)]);
  cIN.setData([rows.t, rows.inv, up(ROM.inv), up(-ROM.ev)]);
}
let lastT = null, ticksSeen = 0, drawing = false;
function draw() {
  drawing = false;
  const r = window.__lastRow;
  $('charts-note').hidden = r.df_deg !== null && r.df_deg !== undefined;
  pose(r.psi_deg, r.theta_deg, r.phi_deg, r.df_deg);
  redraw();
  const f = (x) => x === null || x === undefined ? '—' : `${x.toFixed(1)}°`;
  $('r-phase').textContent = r.phase;
  $('r-faults').textContent = r.fault_names.length ? r.fault_names.join(', ') : 'none';
  $('r-gimbal').textContent = `${f(r.psi_deg)} / ${f(r.theta_deg)} / ${f(r.phi_deg)}`;
  $('r-joint').textContent = `${f(r.df_deg)} / ${f(r.inv_deg)}`;
  $('r-margin').textContent = r.envelope_limit ? `${r.envelope_limit}: ${f(r.envelope_inside_deg)} inside` : '—';
  $('r-margin').className = r.envelope_inside_deg !== null && r.envelope_inside_deg < 2 ? 'warn' : '';
}
bus.addEventListener('ticks', (e) => {
  for (const r of e.detail) {
    if (lastT !== null && r.t_s < lastT - 1) for (const k in rows) rows[k].length = 0;   // a new motion
    lastT = r.t_s;
    rows.t.push(r.t_s); rows.df.push(r.df_deg); rows.inv.push(r.inv_deg); rows.psi.push(r.psi_deg); rows.theta.push(r.theta_deg);
  }
  ticksSeen += e.detail.length;
  window.__ticksSeen = ticksSeen;
  while (rows.t.length && rows.t[0] < lastT - WINDOW_S) for (const k in rows) rows[k].shift();
  window.__lastRow = e.detail[e.detail.length - 1];
  if (!drawing) { drawing = true; requestAnimationFrame(draw); }   // one drawing per frame the browser can give
});

// ---------------------------------------------------------------- control: lease, home, session, run
const on = (id, ev, fn) => { const el = $(id); if (el) el.addEventListener(ev, fn); };
const set = (id, k, v) => { const el = $(id); if (el) el[k] = v; };
const PROBLEM_TITLES = {busy: 'The rig is busy.', absent: 'The rig is absent.', faulted: 'The rig is faulted.',
                        'not homed': 'The rig is not homed.'};
function controls() {
  const s = state;
  if (!s || !V.open) return;
  const mine = s.you_control, moving = s.motion && s.motion.active;
  $('take').hidden = mine;
  $('release').hidden = !mine;
  $('take').disabled = !!s.lease && !mine;
  $('home').disabled = !mine || moving;
  $('check').disabled = !mine || moving;
  set('problem-home', 'disabled', !mine || moving);
  set('problem-check', 'disabled', !mine || moving);
  set('session', 'disabled', !mine || moving || !V.rom);
  set('run', 'disabled', !mine || moving || !planId);
  set('plan', 'disabled', !mine || moving || !($('plan-protocol') && $('plan-protocol').options.length));
  $('lease-line').textContent = mine ? 'This page controls the rig. Other pages watch.' :
      s.lease ? `Watching: ${s.lease.who} controls the rig since ${s.lease.since.slice(11, 19)}.` :
      'Nobody controls the rig: take control to home or run.';
}
bus.addEventListener('state', controls);
let reloadAfter = null;
bus.addEventListener('motion', (e) => {
  const m = e.detail;
  controls();
  if (!m || !V.open) return;
  $('motion-line').textContent = `${m.what}: ${m.state}${m.message ? ' — ' + m.message : ''}`;
  $('motion-line').className = 'status ' + m.state;
  // what to do next, else what the record registered (one line each, from the pipeline's result)
  const registered = m.result && m.result.registered && !(m.message || '').includes(m.result.registered) ?
      m.result.registered : '';
  $('motion-advice').textContent = m.rig_problem ? '' : (m.advice || registered);
  $('motion-step').textContent = m.active ? (m.step || '') : '';
  const bar = $('motion-progress');
  bar.hidden = !(m.active && m.progress && m.progress[1] > 0);
  if (!bar.hidden) { bar.max = m.progress[1]; bar.value = m.progress[0]; }
  $('motion-progress-text').textContent = bar.hidden ? '' :
      `${m.progress[0].toFixed(0)} of ${m.progress[1].toFixed(0)}${m.kind === 'run' ? ' s' : ''}`;
  const prob = $('rig-problem');
  prob.hidden = !m.rig_problem || m.active;
  if (m.rig_problem) {
    $('rig-problem-title').textContent = PROBLEM_TITLES[m.rig_problem] || 'The rig cannot be driven.';
    $('rig-problem-text').textContent = m.advice || '';
  }
  const p = $('prompt');
  const mine = state && state.you_control;
  p.hidden = !(m.prompt && mine);
  if (m.prompt) $('prompt-text').textContent = m.prompt.split('. With the foot strapped')[0];
  if (!m.prompt) {                           // each confirmation starts unticked
    for (const c of document.querySelectorAll('.neutral-check')) c.checked = false;
    $('confirm-neutral').disabled = true;
  }
  // a finished session or run changes what the record holds: show it (once, when this page started it)
  if (!m.active && reloadAfter === m.id) {
    reloadAfter = null;
    if (m.kind === 'session') {                                            // the model, the designer: a new page
      sessionStorage.setItem('ankle-retake', '1');                         // which takes control again
      setTimeout(() => location.reload(), 300);
    }
    else refreshFiles();                                                   // keep the live view of the run on screen
  }
});
for (const c of document.querySelectorAll('.neutral-check')) c.addEventListener('change', () => {
  $('confirm-neutral').disabled = ![...document.querySelectorAll('.neutral-check')].every((x) => x.checked);
});
on('confirm-neutral', 'click', () => post('/api/answer', {yes: true}));
on('cancel-neutral', 'click', () => post('/api/answer', {yes: false}));
on('take', 'click', async () => {
  const r = await post('/api/lease');
  if (!r.ok) $('lease-line').textContent = r.data.error;
  else window.dispatchEvent(new Event('leased'));
});
on('release', 'click', async () => {
  const r = await post('/api/lease/release');
  if (!r.ok) $('lease-line').textContent = r.data.error;
});
async function home() {
  const r = await post('/api/home', {pid: V.pid});
  if (!r.ok) $('motion-line').textContent = r.data.error;
}
async function check() {
  const r = await post('/api/check', {});
  if (!r.ok) $('motion-line').textContent = r.data.error;
}
on('home', 'click', home);
on('problem-home', 'click', home);
on('check', 'click', check);
on('problem-check', 'click', check);
on('session', 'click', async () => {
  $('session-error').textContent = '';
  const r = await post('/api/session', {pid: V.pid, visit: V.visit, duration_s: $('session-s').value,
                                        first_s: $('first-s').value, resume: $('session').textContent.startsWith('Continue')});
  if (!r.ok) $('session-error').textContent = r.data.error;
  else reloadAfter = r.data.motion.id;
});
async function refreshFiles() {
  const r = await fetch(location.href);
  const doc = new DOMParser().parseFromString(await r.text(), 'text/html');
  const fresh = doc.getElementById('files-card');
  if (fresh) $('files-card').innerHTML = fresh.innerHTML;
  window.__filesRefreshed = (window.__filesRefreshed || 0) + 1;
}
on('run', 'click', async () => {
  $('run-error').textContent = '';
  const r = await post('/api/run', {pid: V.pid, visit: V.visit, plan_id: planId});
  if (!r.ok) {
    $('run-error').textContent = r.data.error;
    if (r.data.plan_id) {                   // a stale page: now it shows the current plan (and runs that one only if asked again)
      planId = r.data.plan_id;
      $('plan-line').textContent = `The visit's current plan: ${planId.slice(7, 19)}… (planned since this page was loaded).`;
      controls();
    }
  } else reloadAfter = r.data.motion.id;
});
on('plan', 'click', async () => {
  $('plan-line').textContent = 'planning…';
  const r = await post('/api/plan', {pid: V.pid, visit: V.visit, name: $('plan-protocol').value});
  if (!r.ok) { $('plan-line').textContent = r.data.error; return; }
  planId = r.data.plan_id;
  $('plan-line').textContent = `Planned ${r.data.protocol}: ${r.data.duration_s.toFixed(1)} s (${planId.slice(7, 19)}…). ` +
      (r.data.recorded_ok ? `Record: ${r.data.recorded}.` : r.data.recorded);
  controls();
});

// ---------------------------------------------------------------- protocol designer and preview
if ($('design')) {
const KIND_FIELDS = {dfpf: ['df_deg', 'pf_deg'], inev: ['inv_deg', 'ev_deg'], circumduction: ['df_deg', 'pf_deg', 'inv_deg', 'ev_deg']};
const ALL = ['df_deg', 'pf_deg', 'inv_deg', 'ev_deg'];
const body = document.querySelector('#exercises tbody');
function addExercise(e) {
  const tr = document.createElement('tr');
  const cell = (html) => { const td = document.createElement('td'); td.innerHTML = html; tr.appendChild(td); return td; };
  cell('');
  cell(`<select data-k="kind"><option value="dfpf">DF/PF</option><option value="inev">IN/EV</option><option value="circumduction">circumduction</option></select>`);
  for (const k of ALL) cell(`<input data-k="${k}" size="4" inputmode="decimal">`);
  for (const k of ['reps', 'max_speed_dps', 'hold_s', 'period_s']) cell(`<input data-k="${k}" size="4" inputmode="decimal">`);
  cell('<button type="button" class="remove" title="remove">✕</button>');
  for (const [k, v] of Object.entries(e)) tr.querySelector(`[data-k=${k}]`).value = v;
  body.appendChild(tr);
  tr.querySelector('.remove').addEventListener('click', () => { tr.remove(); renumber(); edited(); });
  tr.querySelector('[data-k=kind]').addEventListener('change', () => { kindFields(tr); edited(); });
  for (const i of tr.querySelectorAll('input')) i.addEventListener('input', edited);
  kindFields(tr);
  renumber();
}
function kindFields(tr) {
  const kind = tr.querySelector('[data-k=kind]').value;
  for (const k of ALL) tr.querySelector(`[data-k=${k}]`).disabled = !KIND_FIELDS[kind].includes(k);
}
function renumber() { [...body.rows].forEach((r, i) => { r.cells[0].textContent = i + 1; }); }
function protocol() {
  const ex = [...body.rows].map((tr) => {
    const kind = tr.querySelector('[data-k=kind]').value;
    const e = {kind};
    for (const i of tr.querySelectorAll('input')) if (!i.disabled && i.value.trim() !== '') e[i.dataset.k] = i.value.trim();
    return e;
  });
  return {rest_s: $('rest_s').value, exercise: ex};
}
function markField(field) {
  for (const i of document.querySelectorAll('#design .bad')) i.classList.remove('bad');
  const m = field && field.match(/^exercise\[(\d+)\](?:\.(\w+))?$/);
  if (m && body.rows[m[1] - 1]) {
    const el = m[2] ? body.rows[m[1] - 1].querySelector(`[data-k=${m[2]}]`) : body.rows[m[1] - 1];
    if (el) el.classList.add('bad');
  } else if (field === 'rest_s') $('rest_s').classList.add('bad');
}
const pj = new uPlot({width: 900, height: 190, title: 'Preview: joint angles about the patient\'s axes (deg)',
  legend: {live: false}, scales: {x: {time: false}}, axes: [{label: 's'}, {label: 'deg'}],
  series: [{label: 't'}, {label: 'DF (+) / PF (−)', stroke: '#2563eb', width: 2}, {label: 'INV (+) / EV (−)', stroke: '#7c3aed', width: 2},
           {label: `DF limit ${V.rom.df}°`, stroke: '#dc2626', dash: [6, 4]}, {label: `PF limit ${V.rom.pf}°`, stroke: '#dc2626', dash: [6, 4]},
           {label: `INV limit ${V.rom.inv}°`, stroke: '#f59e0b', dash: [3, 3]}, {label: `EV limit ${V.rom.ev}°`, stroke: '#f59e0b', dash: [3, 3]}]},
  [[0], [null], [null], [null], [null], [null], [null]], $('preview-joint'));
const pg = new uPlot({width: 900, height: 160, title: 'Preview: gimbal angles (deg)', legend: {live: false}, scales: {x: {time: false}},
  axes: [{label: 's'}, {label: 'deg'}],
  series: [{label: 't'}, {label: 'outer ψ', stroke: '#3b82f6', width: 2}, {label: 'inner θ', stroke: '#10b981', width: 2}]},
  [[0], [null], [null]], $('preview-gimbal'));
let seq = 0, timer = null, lastGood = false;
function edited() {
  $('save-protocol').disabled = true;
  clearTimeout(timer);
  timer = setTimeout(previewNow, 350);
}
async function previewNow() {
  if (!hasModel) return;
  const my = ++seq;
  $('preview-line').textContent = 'planning the preview…';
  const r = await post('/api/preview', {pid: V.pid, visit: V.visit, protocol: protocol(), seq: my});
  if (my !== seq) return;                    // a newer edit is on its way
  if (!r.ok) {
    lastGood = false;
    $('design-error').textContent = r.data.error;
    markField(r.data.field);
    $('preview-line').textContent = 'Nothing can be saved until the protocol is valid.';
    return;
  }
  lastGood = true;
  markField(null);
  $('design-error').textContent = '';
  const d = r.data, n = d.t.length, c = (v) => Array(n).fill(v);
  pj.setData([d.t, d.df, d.inv, c(V.rom.df), c(-V.rom.pf), c(V.rom.inv), c(-V.rom.ev)]);
  pg.setData([d.t, d.psi, d.theta]);
  $('preview-line').textContent = `Duration ${d.duration_s.toFixed(1)} s (${(d.duration_s / 60).toFixed(1)} min): ` +
      d.exercises.map((e) => `${e.label} ${e.duration_s.toFixed(1)} s`).join(', ') +
      (d.warnings.length ? ` — ${d.warnings.join('; ')}` : '');
  $('save-protocol').disabled = false;
  window.__previewDone = my;
}
$('rest_s').addEventListener('input', edited);
$('add-exercise').addEventListener('click', () => { addExercise({kind: 'inev', inv_deg: Math.min(10, V.rom.inv), ev_deg: Math.min(5, V.rom.ev), reps: 2, max_speed_dps: 15, hold_s: 0.5}); edited(); });
$('save-protocol').addEventListener('click', async () => {
  const r = await post('/api/protocol', {pid: V.pid, name: $('protocol-name').value, protocol: protocol()});
  if (!r.ok) { $('design-error').textContent = r.data.error; markField(r.data.field); $('save-line').textContent = 'not saved'; return; }
  $('save-line').textContent = `saved as ${r.data.saved}`;
  const sel = $('plan-protocol');
  sel.innerHTML = r.data.protocols.map((p) => `<option>${p}</option>`).join('');
  sel.value = r.data.saved;
  $('plan').disabled = false;
});
addExercise({kind: 'dfpf', df_deg: Math.min(10, V.rom.df), pf_deg: Math.min(15, V.rom.pf), reps: 2, max_speed_dps: 20, hold_s: 0.5});
if (hasModel) edited();
}
if (state) { controls(); bus.dispatchEvent(new CustomEvent('motion', {detail: state.motion})); }
async function retake() {                  // after this page reloaded itself: control again, once the old page is gone
  for (let i = 0; i < 20; i++) {
    const r = await post('/api/lease');
    if (r.ok) return;
    await new Promise((ok) => setTimeout(ok, 250));
  }
}
if (V.open && sessionStorage.getItem('ankle-retake')) { sessionStorage.removeItem('ankle-retake'); retake(); }
window.__visitReady = true;
