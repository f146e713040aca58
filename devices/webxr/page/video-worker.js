// video.js's worker: the /ws/video socket and the decoder, off the page's main thread (which runs
// the XR frame loop: a message or a decoded frame waits for no XR frame here). It posts each decoded
// frame to video.js (a VideoFrame, an ImageBitmap for JPEG, or, for a software-decoded frame while
// the page draws in XR, its I420 planes: uploading those to WebGL is far cheaper in a software GL),
// acknowledges it to the sink ("decoded": the sink sends only a few frames ahead), answers the
// sink's pings and reports every frame's received / decoded / drawn times (drawn: from video.js).

const HEADER_BYTES = 22; // devices/webxr/video.py HEADER: "XV", version, flags, seq, send_us, w, h, camera
const KEYFRAME = 1, JPEG = 2, SBS = 4;
const REPORT_EVERY_MS = 100;
const RECORDS_KEPT = 256;

const clockUs = () => Math.round((performance.timeOrigin + performance.now()) * 1000);

const stats = {
  codec: '', received: 0, decoded: 0, skippedWaitingKey: 0, overtaken: 0, errors: 0,
  keyframeRequests: 0, reports: 0, state: 'connecting',
};
let ws = null, hello = null, decoder = null, waitingKey = true, planes = false, lastPosted = -1;
let codec = 'h264', camera = null;
const records = new Map(); // seq -> [seq, received, decoded, drawn]
let outbox = [];

self.onmessage = (ev) => {
  const m = ev.data;
  if (m.type === 'start') {
    // a browser whose workers lack WebCodecs (the page found it on its main thread) gets JPEG too
    codec = stats.codec = m.codec === 'h264' && typeof VideoDecoder === 'undefined' ? 'jpeg' : m.codec;
    camera = m.camera;
    planes = !!m.planes;
    connect(m.url);
    setInterval(flush, REPORT_EVERY_MS);
  } else if (m.type === 'mode') {
    planes = !!m.planes;
  } else if (m.type === 'drawn') {
    const rec = records.get(m.seq);
    if (rec) { rec[3] = m.t; finish(m.seq); }
  } else if (m.type === 'replaced') {
    finish(m.seq);
  }
};

function status(text) { self.postMessage({ type: 'status', text }); }

function connect(url) {
  ws = new WebSocket(url);
  ws.binaryType = 'arraybuffer';
  ws.onopen = () => {
    stats.state = 'hello';
    const msg = { type: 'hello', codec };
    if (camera) msg.camera = camera;
    ws.send(JSON.stringify(msg));
  };
  ws.onmessage = (ev) => (typeof ev.data === 'string' ? onText(ev.data) : onBinary(ev.data));
  ws.onclose = () => {
    stats.state = 'closed';
    status('video: disconnected, retrying');
    resetDecoder();
    setTimeout(() => connect(url), 2000);
  };
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
}

function onText(text) {
  let msg;
  try { msg = JSON.parse(text); } catch (e) { return; }
  if (msg.type === 'ping') {
    send({ type: 'pong', sent: msg.sent, page: clockUs() });
  } else if (msg.type === 'hello') {
    hello = msg;
    codec = stats.codec = msg.codec;
    stats.state = 'streaming';
    status(`video: ${msg.codec === 'h264' ? 'H.264 (WebCodecs)' : 'JPEG'} ${msg.width}x${msg.height}` +
      ` ${msg.cameras[msg.camera] || ''}`);
    if (msg.codec === 'h264') makeDecoder();
  } else if (msg.type === 'refused') {
    stats.state = 'refused';
    status(`video refused: ${msg.reason}`);
  }
}

function makeDecoder() {
  decoder = new VideoDecoder({
    output: onFrame,
    error: () => {
      stats.errors++;
      resetDecoder();
      if (hello && hello.codec === 'h264') makeDecoder();
      askKeyframe();
    },
  });
  // no description: the access units are Annex-B with SPS/PPS in band
  decoder.configure({ codec: hello.codec_string, optimizeForLatency: true });
  waitingKey = true;
}

function resetDecoder() {
  if (decoder && decoder.state !== 'closed') {
    try { decoder.close(); } catch (e) { /* closed already */ }
  }
  decoder = null;
  waitingKey = true;
}

function askKeyframe() {
  stats.keyframeRequests++;
  send({ type: 'keyframe' });
}

let meta = { sbs: false };

function onBinary(buf) {
  const received = clockUs();
  if (buf.byteLength <= HEADER_BYTES) return;
  const dv = new DataView(buf);
  if (dv.getUint8(0) !== 0x58 || dv.getUint8(1) !== 0x56) return; // "XV"
  const flags = dv.getUint8(3);
  const seq = dv.getUint32(4, true);
  const data = new Uint8Array(buf, HEADER_BYTES);
  stats.received++;
  meta = { sbs: !!(flags & SBS) };
  const rec = [seq, received, null, null];
  if (flags & JPEG) {
    records.set(seq, rec);
    createImageBitmap(new Blob([data], { type: 'image/jpeg' })).then(
      (bmp) => decoded(seq, bmp, bmp.width, bmp.height, clockUs(), null),
      () => { stats.errors++; finish(seq); },
    );
    return;
  }
  if (!decoder || decoder.state !== 'configured') return;
  const key = !!(flags & KEYFRAME);
  if (waitingKey && !key) {
    stats.skippedWaitingKey++;
    return;
  }
  waitingKey = false;
  records.set(seq, rec);
  try {
    decoder.decode(new EncodedVideoChunk({ type: key ? 'key' : 'delta', timestamp: seq, data }));
  } catch (e) {
    stats.errors++;
    finish(seq);
    resetDecoder();
    makeDecoder();
    askKeyframe();
  }
}

function onFrame(frame) {
  const at = clockUs();
  const seq = frame.timestamp;
  if (!planes || frame.format !== 'I420') {
    decoded(seq, frame, frame.displayWidth, frame.displayHeight, at, null);
    return;
  }
  const buf = new Uint8Array(frame.allocationSize());
  const w = frame.visibleRect.width, h = frame.visibleRect.height;
  frame.copyTo(buf).then(
    (layout) => { frame.close(); decoded(seq, null, w, h, at, { buf, layout, w, h }); },
    () => decoded(seq, frame, frame.displayWidth, frame.displayHeight, at, null),
  );
}

function decoded(seq, image, w, h, at, yuv) {
  const rec = records.get(seq);
  if (!rec || seq <= lastPosted) { // late (a JPEG overtaken by a newer one): drop it
    if (image) image.close();
    stats.overtaken++;
    if (rec) finish(seq);
    return;
  }
  rec[2] = at;
  stats.decoded++;
  lastPosted = seq;
  send({ type: 'decoded', seq });
  const transfer = [image || yuv.buf.buffer];
  self.postMessage({ type: 'frame', seq, w, h, sbs: meta.sbs, image, planes: yuv }, transfer);
}

function finish(seq) {
  const rec = records.get(seq);
  if (rec) {
    records.delete(seq);
    outbox.push(rec);
  }
}

function flush() {
  // frames never drawn (no draw calls: a hidden page) are reported as such
  if (records.size > RECORDS_KEPT) {
    for (const seq of [...records.keys()].slice(0, records.size - RECORDS_KEPT)) finish(seq);
  }
  if (outbox.length) {
    send({ type: 'report', frames: outbox });
    stats.reports += outbox.length;
    outbox = [];
  }
  self.postMessage({ type: 'stats', stats: { ...stats } });
}
