// xrtk's WebXR page: enters VR/AR, streams tracking to xrtk, hands video drawing to video.js.
//
// One binary WebSocket message per XR frame (layout: devices/webxr/wire.py). The socket URL
// carries the session token (from this page's URL) and a page id kept in sessionStorage, so a
// reload is the same page to xrtk. video.js is optional: import('./video.js') inside try/catch;
// when present, startVideo({token, base, gl, page, preview, report}) returns an object with
// drawXR(gl, view, viewport, eyeIndex) (per view, after the XRWebGLLayer framebuffer is bound)
// and drawPreview() (before entering VR, into its own element inside #preview).

const MAGIC0 = 0x57, MAGIC1 = 0x58, VERSION = 1, KIND_TRACKING = 1;
const F_HEAD = 1, F_LEFT = 2, F_RIGHT = 4, F_LEFT_HAND = 8, F_RIGHT_HAND = 16,
  F_VISIBLE = 32, F_AR = 64, F_EMULATED = 128;
const HEADER = 28, POSE = 28, CONTROLLER = 56, HAND = 4 + 25 * 32;
const MAX_MESSAGE = HEADER + POSE + 2 * CONTROLLER + 2 * HAND;
const JOINTS = [
  "wrist",
  "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
  "index-finger-metacarpal", "index-finger-phalanx-proximal", "index-finger-phalanx-intermediate",
  "index-finger-phalanx-distal", "index-finger-tip",
  "middle-finger-metacarpal", "middle-finger-phalanx-proximal", "middle-finger-phalanx-intermediate",
  "middle-finger-phalanx-distal", "middle-finger-tip",
  "ring-finger-metacarpal", "ring-finger-phalanx-proximal", "ring-finger-phalanx-intermediate",
  "ring-finger-phalanx-distal", "ring-finger-tip",
  "pinky-finger-metacarpal", "pinky-finger-phalanx-proximal", "pinky-finger-phalanx-intermediate",
  "pinky-finger-phalanx-distal", "pinky-finger-tip",
];
// the close code of a socket replaced by a newer one of the same page id (devices/webxr/server.py)
const REPLACED = 4001;
// a socket with more than this unsent is congested: the frame is skipped (latest-value)
const MAX_BUFFERED = 16384;

const params = new URLSearchParams(location.search);
const token = params.get("token") || "";
const pageId = (() => {
  let id = sessionStorage.getItem("xrtk-page");
  if (!id) {
    const b = crypto.getRandomValues(new Uint8Array(9));
    id = btoa(String.fromCharCode(...b)).replace(/\+/g, "-").replace(/\//g, "_");
    sessionStorage.setItem("xrtk-page", id);
  }
  return id;
})();

const $ = (id) => document.getElementById(id);
// what tests and the benchmark read (window.xrtk)
const state = {
  page: pageId, conn: "connecting", opened: false, token: "checking", driving: false,
  robot: "", pipeline: "", session: "", vr: false, ar: false, sent: 0, skipped: 0,
  frames: 0, status: null, video: false,
};
window.xrtk = { state, enter: (mode) => enter(mode) };

let ws = null;
let seq = 0;
let retry = 0;
let xrSession = null;
let refSpace = null;
let gl = null;
let video = null;
const buf = new ArrayBuffer(MAX_MESSAGE);
const dv = new DataView(buf);

function setDot(id, cls) { $(id).className = "dot " + cls; }

function render() {
  $("conn").textContent = state.conn;
  setDot("conn-dot", state.conn === "connected" ? "ok" : ["refused", "replaced"].includes(state.conn) ? "bad" : "warn");
  $("token").textContent = state.token;
  setDot("token-dot", state.token === "accepted" ? "ok" : state.token === "checking" ? "warn" : "bad");
  const drive = !state.opened ? "not connected" : state.driving ? "this page"
    : state.status && state.status.driven ? "another page drives" : "on Enter VR";
  $("driving").textContent = drive;
  setDot("drive-dot", state.driving ? "ok" : state.opened ? "warn" : "idle");
  $("robot").textContent = state.robot || (state.opened ? "no robot named" : "waiting for xrtk…");
  $("pipeline").textContent = state.pipeline ? `pipeline ${state.pipeline}` : "";
}

function message(text) { $("message").textContent = text || ""; }

// ---- the socket --------------------------------------------------------------------------------

function socketUrl(path) {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}${path}?token=${encodeURIComponent(token)}&page=${encodeURIComponent(pageId)}`;
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
}

function inputsInfo() {
  if (!xrSession) return [];
  return Array.from(xrSession.inputSources, (s) => ({
    handedness: s.handedness, targetRayMode: s.targetRayMode, profiles: Array.from(s.profiles),
    hand: !!s.hand, gamepad: !!s.gamepad,
  }));
}

function connect() {
  state.conn = "connecting";
  render();
  const sock = new WebSocket(socketUrl("/ws/tracking"));
  sock.binaryType = "arraybuffer";
  ws = sock;
  let opened = false;
  sock.onopen = () => {
    opened = true;
    retry = 0;
    seq = 0;
    state.opened = true;
    state.conn = "connected";
    sock.send(JSON.stringify({
      type: "hello", ua: navigator.userAgent, xr: { vr: state.vr, ar: state.ar }, inputs: inputsInfo(),
    }));
    if (xrSession) send({ type: "session", mode: state.session });
    render();
  };
  sock.onmessage = (ev) => {
    if (typeof ev.data !== "string") return;
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    if (msg.type === "status") {
      state.status = msg;
      state.token = msg.token || "accepted";
      state.driving = !!msg.driving;
      state.robot = msg.robot || "";
      state.pipeline = msg.pipeline || "";
      render();
    }
  };
  sock.onclose = (ev) => {
    state.opened = false;
    state.driving = false;
    if (ev.code === REPLACED) {
      // the same page id connected again (a duplicated tab): the newer one is the page now
      state.conn = "replaced";
      message("This page was opened again in another tab, which now drives: reload this one to use it here.");
      render();
      return;
    }
    if (!opened) {
      // refused before opening: the token (xrtk restarted with a new one) or the origin
      state.conn = "refused";
      state.token = retry >= 1 ? "refused: open the URL xrtk printed" : state.token;
      message(retry >= 1 ? "xrtk refused this page (token or origin): open the URL it printed." : "");
    } else {
      state.conn = "disconnected";
    }
    render();
    retry += 1;
    setTimeout(connect, Math.min(5000, 500 * retry));
  };
}

// ---- tracking -----------------------------------------------------------------------------------

function writePose(off, t) {
  const p = t.position, q = t.orientation;
  dv.setFloat32(off, p.x, true); dv.setFloat32(off + 4, p.y, true); dv.setFloat32(off + 8, p.z, true);
  dv.setFloat32(off + 12, q.x, true); dv.setFloat32(off + 16, q.y, true);
  dv.setFloat32(off + 20, q.z, true); dv.setFloat32(off + 24, q.w, true);
  return off + POSE;
}

function writeController(off, frame, src) {
  const pose = frame.getPose(src.gripSpace || src.targetRaySpace, refSpace);
  if (!pose) return -1;
  off = writePose(off, pose.transform);
  const gp = src.gamepad;
  const b = gp ? gp.buttons : [], a = gp ? gp.axes : [];
  dv.setFloat32(off, b[0] ? b[0].value : 0, true);
  dv.setFloat32(off + 4, b[1] ? b[1].value : 0, true);
  for (let i = 0; i < 4; i++) dv.setFloat32(off + 8 + 4 * i, i < a.length ? a[i] : 0, true);
  let pressed = 0;
  for (let i = 0; i < Math.min(16, b.length); i++) if (b[i] && b[i].pressed) pressed |= 1 << i;
  dv.setUint16(off + 24, pressed, true);
  dv.setUint8(off + 26, Math.min(255, b.length));
  dv.setUint8(off + 27, Math.min(255, a.length));
  return off + 28;
}

function writeHand(off, frame, hand) {
  const maskAt = off;
  let mask = 0;
  off += 4;
  for (let j = 0; j < JOINTS.length; j++) {
    const space = hand.get(JOINTS[j]);
    const pose = space ? frame.getJointPose(space, refSpace) : null;
    if (pose) {
      mask |= 1 << j;
      writePose(off, pose.transform);
      dv.setFloat32(off + 28, pose.radius || 0, true);
    } else {
      for (let k = 0; k < 8; k++) dv.setFloat32(off + 4 * k, k === 6 ? 1 : 0, true);
    }
    off += 32;
  }
  dv.setUint32(maskAt, mask >>> 0, true);
  return off;
}

function sendTracking(time, frame, viewer) {
  if (!ws || ws.readyState !== WebSocket.OPEN) return;
  if (ws.bufferedAmount > MAX_BUFFERED) { state.skipped += 1; return; }
  let flags = 0;
  let off = HEADER;
  if (viewer) {
    off = writePose(off, viewer.transform);
    flags |= F_HEAD | (viewer.emulatedPosition ? F_EMULATED : 0);
  }
  const sources = { left: null, right: null };
  const hands = { left: null, right: null };
  for (const src of xrSession.inputSources) {
    if (src.handedness !== "left" && src.handedness !== "right") continue;
    if (src.hand) hands[src.handedness] = src.hand;
    else if (src.targetRayMode === "tracked-pointer") sources[src.handedness] = src;
  }
  for (const [side, bit] of [["left", F_LEFT], ["right", F_RIGHT]]) {
    if (!sources[side]) continue;
    const end = writeController(off, frame, sources[side]);
    if (end > 0) { off = end; flags |= bit; }
  }
  for (const [side, bit] of [["left", F_LEFT_HAND], ["right", F_RIGHT_HAND]]) {
    if (!hands[side]) continue;
    off = writeHand(off, frame, hands[side]);
    flags |= bit;
  }
  if (xrSession.visibilityState === "visible") flags |= F_VISIBLE;
  if (state.session === "immersive-ar") flags |= F_AR;
  seq += 1;
  dv.setUint8(0, MAGIC0); dv.setUint8(1, MAGIC1); dv.setUint8(2, VERSION); dv.setUint8(3, KIND_TRACKING);
  dv.setUint32(4, seq >>> 0, true);
  dv.setFloat64(16, time, true);
  dv.setUint16(24, flags, true);
  dv.setUint16(26, 0, true);
  dv.setFloat64(8, performance.timeOrigin + performance.now(), true);
  ws.send(buf.slice(0, off));
  state.sent += 1;
}

// ---- XR -----------------------------------------------------------------------------------------

function onXRFrame(time, frame) {
  const session = frame.session;
  session.requestAnimationFrame(onXRFrame);
  state.frames += 1;
  const viewer = frame.getViewerPose(refSpace);
  const layer = session.renderState.baseLayer;
  gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
  // AR: transparent, so the passthrough shows around the video; VR: a dark room
  if (state.session === "immersive-ar") gl.clearColor(0, 0, 0, 0);
  else gl.clearColor(0.06, 0.07, 0.09, 1.0);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  if (viewer) {
    viewer.views.forEach((view, eye) => {
      const vp = layer.getViewport(view);
      if (!vp) return;
      gl.viewport(vp.x, vp.y, vp.width, vp.height);
      if (video) {
        try { video.drawXR(gl, view, vp, eye); } catch (e) { console.warn("video.drawXR:", e); }
      }
    });
  }
  sendTracking(time, frame, viewer);
}

async function enter(mode) {
  if (xrSession || !navigator.xr) return false;
  try {
    const session = await navigator.xr.requestSession(mode, {
      requiredFeatures: ["local"], optionalFeatures: ["hand-tracking"],
    });
    await gl.makeXRCompatible();
    session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl) });
    refSpace = await session.requestReferenceSpace("local");
    xrSession = session;
    state.session = mode;
    session.addEventListener("inputsourceschange", () => send({ type: "inputs", inputs: inputsInfo() }));
    session.addEventListener("end", () => {
      xrSession = null;
      refSpace = null;
      state.session = "";
      send({ type: "session", mode: "" });
      render();
      requestAnimationFrame(preview);
    });
    send({ type: "session", mode });
    send({ type: "inputs", inputs: inputsInfo() });
    session.requestAnimationFrame(onXRFrame);
    message("");
    render();
    return true;
  } catch (e) {
    message(`Could not start ${mode}: ${e.message || e}`);
    return false;
  }
}

function preview() {
  if (xrSession) return;
  if (video && video.drawPreview) {
    try { video.drawPreview(); } catch (e) { console.warn("video.drawPreview:", e); }
  }
  requestAnimationFrame(preview);
}

async function startVideo() {
  try {
    const mod = await import("./video.js");
    video = await mod.startVideo({
      token, base: location, gl, page: pageId, preview: $("preview"),
      report: (obj) => send({ ...obj, type: "report" }),
    });
    state.video = !!video;
  } catch (e) {
    video = null; // the page works without video
  }
}

async function main() {
  render();
  const canvas = document.createElement("canvas");
  gl = canvas.getContext("webgl2", { xrCompatible: true, alpha: false, antialias: false })
    || canvas.getContext("webgl", { xrCompatible: true, alpha: false, antialias: false });
  connect();
  if (!navigator.xr) {
    message("This browser has no WebXR: open the page in the headset's browser (https, or localhost).");
    $("device").textContent = "no WebXR";
    setDot("device-dot", "bad");
  } else {
    const [vr, ar] = await Promise.all(["immersive-vr", "immersive-ar"].map(
      (m) => navigator.xr.isSessionSupported(m).catch(() => false)));
    state.vr = vr; state.ar = ar;
    $("enter-vr").disabled = !vr;
    $("enter-ar").hidden = !ar;
    $("device").textContent = vr ? (ar ? "VR and AR" : "VR") : "no immersive VR";
    setDot("device-dot", vr ? "ok" : "bad");
    $("enter-vr").addEventListener("click", () => enter("immersive-vr"));
    $("enter-ar").addEventListener("click", () => enter("immersive-ar"));
    send({ type: "hello", ua: navigator.userAgent, xr: { vr, ar }, inputs: [] });
  }
  await startVideo();
  requestAnimationFrame(preview);
  render();
}

main();
