// The live view's 3-D foot on the gimbals with its two axes, frame A (X anterior, Y up, Z lateral).
// One scene for both places it is drawn: a worker with the page's canvas handed over (software GL's
// frames then never hold the page, nor its stop button, H42) or, where a browser cannot, the page.
import * as THREE from '/static/vendor/three/three.module.js';

export const CAMERA = {fov: 40, at: [0.42, 0.34, 0.6], target: [0.02, 0.06, 0]};

// canvas: an HTMLCanvasElement or an OffscreenCanvas; model: {ttj, stj, signs} or null (no axes drawn)
export function footView(canvas, model) {
  const renderer = new THREE.WebGLRenderer({canvas, antialias: false, preserveDrawingBuffer: true});   // (software GL here: no MSAA)
  renderer.setPixelRatio(1);
  const camera = new THREE.PerspectiveCamera(CAMERA.fov, canvas.width / canvas.height, 0.01, 10);
  camera.position.fromArray(CAMERA.at);
  camera.lookAt(...CAMERA.target);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4f6f8);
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
  const hasModel = !!model;                  // (three.js hides an object only for visible === false)
  const T = hasModel ? new THREE.Vector3(...model.ttj) : new THREE.Vector3(0, 0, 1);
  const S0 = hasModel ? new THREE.Vector3(...model.stj) : new THREE.Vector3(1, 0.7, 0.3);
  const sDF = hasModel ? model.signs[0] : 1;
  ttjLine.line.visible = ttjLine.tip.visible = stjLine.line.visible = stjLine.tip.visible = hasModel;
  const STJ_AT = new THREE.Vector3(-0.075, 0.055, 0);
  function setPose(psi, theta, phi, df) {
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
  }
  function setLook(at) {                     // the camera's position and quaternion, as the page's mouse left them
    camera.position.fromArray(at, 0);
    camera.quaternion.fromArray(at, 3);
  }
  const render = () => renderer.render(scene, camera);
  setPose(0, 0, 0, 0);
  render();
  return {setPose, setLook, render, pose: (...a) => { setPose(...a); render(); }, look: (at) => { setLook(at); render(); }};
}

if (typeof WorkerGlobalScope !== 'undefined' && self instanceof WorkerGlobalScope) {
  let view = null, next = null, due = false, frames = 0;
  const later = self.requestAnimationFrame ? (f) => self.requestAnimationFrame(f) : (f) => setTimeout(f, 0);
  function drawNext() {                    // the newest pose and camera only: a slow frame skips, never queues
    due = false;
    if (next.pose) view.setPose(...next.pose);
    if (next.look) view.setLook(next.look);
    view.render();
    next = {};
    frames += 1;
    self.postMessage({frames});
  }
  self.onmessage = (e) => {
    const m = e.data;
    if (m.canvas) { view = footView(m.canvas, m.model); next = {}; self.postMessage({frames}); return; }
    if (m.pose) next.pose = m.pose;
    if (m.look) next.look = m.look;
    if (!due) { due = true; later(drawNext); }
  };
}
