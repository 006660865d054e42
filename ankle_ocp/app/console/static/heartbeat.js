// The controlling page's heartbeat, in a worker so that a hidden tab's timer throttling does not
// silence it: 'hb' every 100 ms over its own WebSocket. The tab closed, the laptop asleep or the
// network gone: no heartbeat, and the console soft-stops the motion after 500 ms.
let ws = null;
onmessage = (e) => {
  ws = new WebSocket(e.data.url);
  ws.onopen = () => setInterval(() => { if (ws.readyState === 1) ws.send('hb'); }, 100);
};
