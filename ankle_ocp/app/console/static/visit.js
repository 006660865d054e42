// The visit page: control of the rig (lease, home, run), the live view (a 3-D foot on the gimbals
// with its two axes, strip charts of the joint angles against the ROM) and the protocol designer
// with its plan previewed as it is edited.
import * as THREE from 'three';
import {OrbitControls} from 'three/addons/OrbitControls.js';
import {post, bus, tab, state} from '/static/console.js';
import {CAMERA, footView} from '/static/foot3d.js';

const V = JSON.parse(document.getElementById('visit-data').textContent);
const $ = (id) => document.getElementById(id);
let planId = V.plan_id;

// ---------------------------------------------------------------- 3-D (foot3d.js), turned by the mouse here
const hasModel = !!(V.model && !V.model.error);
const canvas = $('foot3d');
const camera = new THREE.PerspectiveCamera(CAMERA.fov, canvas.width / canvas.height, 0.01, 10);
camera.position.fromArray(CAMERA.at);
const orbit = new OrbitControls(camera, canvas);
orbit.target.fromArray(CAMERA.target);
orbit.update();
const model3d = hasModel ? {ttj: V.model.ttj, stj: V.model.stj, signs: V.model.signs} : null;
window.__view3d = {frames: 0, worker: false, error: null};
let view;
if (canvas.transferControlToOffscreen && window.Worker) {
  const off = canvas.transferControlToOffscreen();
  const w = new Worker('/static/foot3d.js', {type: 'module'});
  w.onmessage = (e) => { window.__view3d.frames = e.data.frames; };
  w.onerror = (e) => { window.__view3d.error = e.message || 'the 3-D view failed'; console.error(window.__view3d.error); };
  w.postMessage({canvas: off, model: model3d}, [off]);
  window.__view3d.worker = true;
  view = {pose: (...a) => w.postMessage({pose: a}), look: (at) => w.postMessage({look: at})};
} else {
  view = footView(canvas, model3d);
}
const pose = view.pose;
const look = () => view.look([...camera.position.toArray(), ...camera.quaternion.toArray()]);
orbit.addEventListener('change', look);
look();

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
const drawn = window.__drawn = {n: 0, ms: 0, max: 0};   // the live view's cost per frame
function draw() {
  const t0 = performance.now();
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
  queueMicrotask(() => {                    // after the charts' own drawing (uPlot commits in a microtask)
    const dt = performance.now() - t0;
    drawn.n += 1; drawn.ms += dt; drawn.max = Math.max(drawn.max, dt);
  });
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
let seq = 0, timer = null, answered = 0, lastGood = false;
window.__previewSettled = () => timer === null && answered === seq;   // no edit waiting for its preview
function edited() {
  $('save-protocol').disabled = true;
  clearTimeout(timer);
  timer = setTimeout(previewNow, 350);
}
async function previewNow() {
  timer = null;
  if (!hasModel) return;
  const my = ++seq;
  $('preview-line').textContent = 'planning the preview…';
  const r = await post('/api/preview', {pid: V.pid, visit: V.visit, protocol: protocol(), seq: my});
  if (my !== seq || timer !== null) return;  // a newer edit is on its way
  answered = my;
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
