// The console's shared page logic: POST with the CSRF token, the WebSocket (state, live rows),
// the lease banner, the stop bar (always visible while anything moves) and the heartbeat worker.
const csrf = document.querySelector('meta[name=csrf]').content;
export const tab = document.querySelector('meta[name=tab]').content;
export const bus = new EventTarget();
export let state = null;

export async function post(url, body = {}) {
  let r;
  try {
    r = await fetch(url, {method: 'POST', headers: {'Content-Type': 'application/json', 'X-CSRF-Token': csrf},
                          body: JSON.stringify({tab, ...body})});
  } catch (e) {
    return {ok: false, status: 0, data: {error: 'the console cannot be reached (is ankle-ocp serve still running?)'}};
  }
  let data;
  try { data = await r.json(); } catch (e) { data = {error: `the console answered ${r.status}`}; }
  return {ok: r.ok, status: r.status, data};
}

let heart = null;
function heartbeat(on) {
  if (on && !heart) {
    heart = new Worker('/static/heartbeat.js');
    heart.postMessage({url: `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws?role=heartbeat&tab=${tab}`});
  } else if (!on && heart) {
    heart.terminate();
    heart = null;
  }
}

function showState(s) {
  state = s;
  const lease = document.getElementById('lease');
  if (s.you_control) lease.textContent = 'you control the rig';
  else if (s.lease) lease.textContent = `controlled by ${s.lease.who} since ${s.lease.since.slice(11, 19)} (you watch)`;
  else lease.textContent = 'nobody controls the rig';
  lease.className = 'lease ' + (s.you_control ? 'mine' : s.lease ? 'other' : 'free');
  heartbeat(s.you_control);
  showMotion(s.motion);
  bus.dispatchEvent(new CustomEvent('state', {detail: s}));
}

function showMotion(m) {
  if (state) state.motion = m;
  const bar = document.getElementById('stopbar');
  bar.hidden = !(m && m.active);
  if (m && m.active) document.getElementById('stopbar-text').textContent =
      m.state === 'waiting' ? `${m.what}: waiting for the neutral confirmation` :
      m.state === 'stopping' ? `${m.what}: stopping` : `${m.what}: moving`;
  bus.dispatchEvent(new CustomEvent('motion', {detail: m}));
}

// The stop acts on the press (not the release): over the open WebSocket at once, and by POST too
// (whichever arrives first stops; stopping is never refused).
let live = null;
async function stop(e) {
  const clicked = Date.now();
  window.__stopClickedAt = clicked / 1000;
  window.__stopPressedAt = (performance.timeOrigin + e.timeStamp) / 1000;   // the browser's press, before the page saw it
  if (live && live.readyState === 1) live.send('stop');
  document.getElementById('stopbar-text').textContent = 'stopping…';
  const r = await post('/api/stop', {clicked_at: clicked / 1000});
  window.__stopAnswer = r.data;
}
const stopButton = document.getElementById('stop');
stopButton.addEventListener('pointerdown', (e) => { if (e.button === 0) stop(e); });
stopButton.addEventListener('keydown', (e) => { if (e.key === 'Enter' || e.key === ' ') stop(e); });

function connect() {
  const ws = live = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws?tab=${tab}`);
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === 'state') showState(msg);
    else if (msg.type === 'motion') showMotion(msg.motion);
    else if (msg.type === 'ticks') bus.dispatchEvent(new CustomEvent('ticks', {detail: msg.rows}));
  };
  ws.onopen = () => { window.__wsOpen = true; };
  ws.onclose = () => {
    window.__wsOpen = false;
    document.getElementById('lease').textContent = 'connection to the console lost: reconnecting…';
    setTimeout(connect, 1000);
  };
}
if (tab) connect();
