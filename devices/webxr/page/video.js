// xrtk's video in the WebXR page: the robot's cameras from /ws/video, decoded with WebCodecs (H.264,
// the stream a headset gets) or, in a browser without an H.264 VideoDecoder, as JPEG pictures
// (createImageBitmap); drawn per eye in XR (left half of a side-by-side picture to eye 0, right half
// to eye 1, a mono picture to both) on a quad in front of the viewer, and into a 2-D preview outside
// XR. The page reports when it received, decoded and drew each frame, so xrtk shows the software part
// of glass-to-glass latency. xr.js calls startVideo() once, then drawXR() per view and drawPreview()
// per animation frame outside XR. ?video=jpeg forces the fallback; ?camera=NAME picks a camera.

const HEADER_BYTES = 22; // devices/webxr/video.py HEADER: "XV", version, flags, seq, send_us, w, h, camera
const KEYFRAME = 1, JPEG = 2, SBS = 4;
const REPORT_EVERY_MS = 100;
const QUAD_DISTANCE_M = 1.5; // the picture hangs this far in front of the eyes
const QUAD_WIDTH_M = 2.0; // and is this wide (about 67 degrees)

const clockUs = () => Math.round((performance.timeOrigin + performance.now()) * 1000);

export async function h264Supported(codec = 'avc1.42E01F') {
  if (typeof VideoDecoder === 'undefined' || typeof VideoDecoder.isConfigSupported !== 'function') return false;
  try {
    return !!(await VideoDecoder.isConfigSupported({ codec, optimizeForLatency: true })).supported;
  } catch (e) {
    return false;
  }
}

export async function startVideo({ token, base = location, gl = null, page = '', preview = null, report = null } = {}) {
  const params = new URL(String(base)).searchParams;
  const forced = params.get('video');
  const codec = forced === 'jpeg' || !(await h264Supported()) ? 'jpeg' : 'h264';
  const webgl2 = gl && typeof WebGL2RenderingContext !== 'undefined' && gl instanceof WebGL2RenderingContext;
  const video = new Video(webgl2 ? gl : null, codec, params.get('camera'), preview, report);
  video.connect(socketUrl(base, token, page));
  globalThis.xrtkVideo = video; // for the tests and the curious
  return video;
}

function socketUrl(base, token, page) {
  const url = new URL('ws/video', String(base));
  url.protocol = url.protocol === 'https:' ? 'wss:' : 'ws:';
  url.search = '';
  url.hash = '';
  if (token) url.searchParams.set('token', token);
  if (page) url.searchParams.set('page', page); // the same Page as the tracking socket's
  return url.href;
}

class Video {
  constructor(gl, codec, camera, previewParent, report) {
    this.codec = codec;
    this.camera = camera;
    this.stats = {
      codec, received: 0, decoded: 0, drawn: 0, drawnXR: 0, drawnPreview: 0, notDrawn: 0,
      skippedWaitingKey: 0, overtaken: 0, errors: 0, keyframeRequests: 0, reports: 0, state: 'connecting',
    };
    this.hello = null;
    this.decoder = null;
    this.waitingKey = true;
    this.latest = null; // {seq, image (VideoFrame or ImageBitmap), w, h, sbs, rec}
    this.uploaded = null;
    this.records = new Map(); // seq -> [seq, received, decoded, drawn]
    this.outbox = [];
    this.ws = null;
    this.gl = gl;
    this.glState = gl ? initGL(gl) : null;
    this.preview = makePreview(previewParent);
    setInterval(() => this.flushReports(), REPORT_EVERY_MS);
    // a summary for the tracking socket's page record (xrtk's page list); the per-frame times go on /ws/video
    if (report) setInterval(() => report({ video: { ...this.stats } }), 1000);
  }

  connect(url) {
    const ws = new WebSocket(url);
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    ws.onopen = () => {
      this.stats.state = 'hello';
      const hello = { type: 'hello', codec: this.codec };
      if (this.camera) hello.camera = this.camera;
      ws.send(JSON.stringify(hello));
    };
    ws.onmessage = (ev) => (typeof ev.data === 'string' ? this.onText(ev.data) : this.onBinary(ev.data));
    ws.onclose = () => {
      this.stats.state = 'closed';
      this.status('video: disconnected, retrying');
      this.resetDecoder();
      setTimeout(() => this.connect(url), 2000);
    };
  }

  send(obj) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify(obj));
  }

  onText(text) {
    let msg;
    try { msg = JSON.parse(text); } catch (e) { return; }
    if (msg.type === 'ping') {
      this.send({ type: 'pong', sent: msg.sent, page: clockUs() });
    } else if (msg.type === 'hello') {
      this.hello = msg;
      this.codec = this.stats.codec = msg.codec;
      this.stats.state = 'streaming';
      this.status(`video: ${msg.codec === 'h264' ? 'H.264 (WebCodecs)' : 'JPEG'} ${msg.width}x${msg.height}` +
        ` ${msg.cameras[msg.camera] || ''}`);
      if (msg.codec === 'h264') this.makeDecoder();
    } else if (msg.type === 'refused') {
      this.stats.state = 'refused';
      this.status(`video refused: ${msg.reason}`);
    }
  }

  makeDecoder() {
    this.decoder = new VideoDecoder({
      output: (frame) => this.onFrame(frame),
      error: () => {
        this.stats.errors++;
        this.resetDecoder();
        if (this.hello && this.hello.codec === 'h264') this.makeDecoder();
        this.askKeyframe();
      },
    });
    // no description: the access units are Annex-B with SPS/PPS in band
    this.decoder.configure({ codec: this.hello.codec_string, optimizeForLatency: true });
    this.waitingKey = true;
  }

  // A software-decoded (I420, in memory) frame goes to WebGL as its three planes, converted in the
  // shader: uploading the VideoFrame itself costs tens of ms in a software GL (SwiftShader). A frame
  // of a hardware decoder (NV12 or on the GPU: a headset's) is uploaded as it is.
  onFrame(frame) {
    const decodedAt = clockUs();
    if (!this.glState || frame.format !== 'I420') {
      this.onDecoded(frame.timestamp, frame, frame.displayWidth, frame.displayHeight, decodedAt, null);
      return;
    }
    const buf = new Uint8Array(frame.allocationSize());
    frame.copyTo(buf).then(
      (layout) => this.onDecoded(frame.timestamp, frame, frame.displayWidth, frame.displayHeight, decodedAt,
        { buf, layout, w: frame.visibleRect.width, h: frame.visibleRect.height }),
      () => this.onDecoded(frame.timestamp, frame, frame.displayWidth, frame.displayHeight, decodedAt, null),
    );
  }

  resetDecoder() {
    if (this.decoder && this.decoder.state !== 'closed') {
      try { this.decoder.close(); } catch (e) { /* closed already */ }
    }
    this.decoder = null;
    this.waitingKey = true;
  }

  askKeyframe() {
    this.stats.keyframeRequests++;
    this.send({ type: 'keyframe' });
  }

  onBinary(buf) {
    const received = clockUs();
    if (buf.byteLength <= HEADER_BYTES) return;
    const dv = new DataView(buf);
    if (dv.getUint8(0) !== 0x58 || dv.getUint8(1) !== 0x56) return; // "XV"
    const flags = dv.getUint8(3);
    const seq = dv.getUint32(4, true);
    const w = dv.getUint16(16, true), h = dv.getUint16(18, true);
    const data = new Uint8Array(buf, HEADER_BYTES);
    this.stats.received++;
    const rec = [seq, received, null, null];
    this.meta = { w, h, sbs: !!(flags & SBS) };
    if (flags & JPEG) {
      this.records.set(seq, rec);
      createImageBitmap(new Blob([data], { type: 'image/jpeg' })).then(
        (bmp) => this.onDecoded(seq, bmp, bmp.width, bmp.height, clockUs(), null),
        () => { this.stats.errors++; this.finish(seq); },
      );
      return;
    }
    if (!this.decoder || this.decoder.state !== 'configured') return;
    const key = !!(flags & KEYFRAME);
    if (this.waitingKey && !key) {
      this.stats.skippedWaitingKey++;
      return;
    }
    this.waitingKey = false;
    this.records.set(seq, rec);
    try {
      this.decoder.decode(new EncodedVideoChunk({ type: key ? 'key' : 'delta', timestamp: seq, data }));
    } catch (e) {
      this.stats.errors++;
      this.finish(seq);
      this.resetDecoder();
      this.makeDecoder();
      this.askKeyframe();
    }
  }

  onDecoded(seq, image, w, h, decodedAt, planes) {
    const rec = this.records.get(seq);
    if (!rec || (this.latest && this.latest.seq > seq)) { // late (a JPEG overtaken): drop it
      image.close();
      this.stats.overtaken++;
      if (rec) this.finish(seq);
      return;
    }
    rec[2] = decodedAt;
    this.stats.decoded++;
    this.send({ type: 'decoded', seq }); // the sink sends no more than a few frames ahead of this
    if (this.latest) {
      if (this.latest.rec[3] === null) this.stats.notDrawn++;
      this.finish(this.latest.seq);
      this.latest.image.close();
    }
    this.latest = { seq, image, w, h, sbs: this.meta ? this.meta.sbs : false, rec, planes };
  }

  finish(seq) {
    const rec = this.records.get(seq);
    if (rec) {
      this.records.delete(seq);
      this.outbox.push(rec);
    }
  }

  flushReports() {
    // frames decoded long ago and still not drawn (no draw calls: a hidden page) are reported as such
    if (this.records.size > 256) {
      for (const seq of [...this.records.keys()].slice(0, this.records.size - 256)) this.finish(seq);
    }
    if (!this.outbox.length) return;
    this.send({ type: 'report', frames: this.outbox });
    this.stats.reports += this.outbox.length;
    this.outbox = [];
  }

  markDrawn(where) {
    const cur = this.latest;
    if (!cur || cur.rec[3] !== null) return;
    cur.rec[3] = clockUs();
    this.stats.drawn++;
    this.stats[where]++;
    this.finish(cur.seq); // its times are complete: report them with the next batch
  }

  // --- XR: one call per view, with the XRWebGLLayer's framebuffer bound --------------------------
  drawXR(gl, view, viewport, eyeIndex) {
    const cur = this.latest;
    const s = this.glState;
    if (!cur || !s) return;
    if (this.uploaded !== cur) {
      upload(gl, s, cur);
      this.uploaded = cur;
    }
    const eyeW = cur.sbs ? cur.w / 2 : cur.w;
    const halfW = QUAD_WIDTH_M / 2, halfH = halfW * (cur.h / eyeW);
    gl.viewport(viewport.x, viewport.y, viewport.width, viewport.height);
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.BLEND);
    gl.useProgram(s.program);
    gl.bindVertexArray(s.vao);
    s.textures.forEach((t, i) => {
      gl.activeTexture(gl.TEXTURE0 + i);
      gl.bindTexture(gl.TEXTURE_2D, t);
    });
    gl.uniform1i(s.uYUV, cur.planes ? 1 : 0);
    gl.uniformMatrix4fv(s.uProj, false, view.projectionMatrix);
    gl.uniform3f(s.uQuad, halfW, halfH, -QUAD_DISTANCE_M);
    const left = cur.sbs && eyeIndex === 1 ? 0.5 : 0.0;
    gl.uniform2f(s.uUV, left, cur.sbs ? 0.5 : 1.0);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
    gl.bindVertexArray(null);
    for (let i = s.textures.length - 1; i >= 0; i--) {
      gl.activeTexture(gl.TEXTURE0 + i);
      gl.bindTexture(gl.TEXTURE_2D, null);
    }
    gl.useProgram(null);
    this.markDrawn('drawnXR');
  }

  // --- outside XR: the whole picture in the 2-D preview ------------------------------------------
  drawPreview() {
    const cur = this.latest;
    if (!cur || cur === this.previewed) return;
    const c = this.preview.canvas;
    if (c.width !== cur.w || c.height !== cur.h) {
      c.width = cur.w;
      c.height = cur.h;
    }
    this.preview.ctx.drawImage(cur.image, 0, 0, cur.w, cur.h);
    this.previewed = cur;
    this.markDrawn('drawnPreview');
  }

  status(text) {
    this.preview.label.textContent = text;
  }
}

function makePreview(parent) {
  const box = document.createElement('div');
  box.id = 'xrtk-video';
  box.style.cssText = 'margin:8px 0;max-width:100%';
  const canvas = document.createElement('canvas');
  canvas.id = 'xrtk-video-preview';
  canvas.width = 2;
  canvas.height = 2;
  canvas.style.cssText = 'max-width:100%;background:#000;display:block';
  const label = document.createElement('div');
  label.id = 'xrtk-video-status';
  label.style.cssText = 'font:12px sans-serif;opacity:.8';
  label.textContent = 'video: connecting';
  box.append(canvas, label);
  (parent || document.body).append(box);
  return { canvas, ctx: canvas.getContext('2d'), label };
}

const VERTEX = `#version 300 es
uniform mat4 proj;
uniform vec3 quad;   // half width, half height, z (view space, metres)
uniform vec2 uv;     // u of the eye's left edge, u width
const vec2 corners[4] = vec2[4](vec2(-1.0, -1.0), vec2(1.0, -1.0), vec2(-1.0, 1.0), vec2(1.0, 1.0));
out vec2 texCoord;
void main() {
  vec2 c = corners[gl_VertexID];
  texCoord = vec2(uv.x + (c.x * 0.5 + 0.5) * uv.y, 0.5 - c.y * 0.5);
  gl_Position = proj * vec4(c.x * quad.x, c.y * quad.y, quad.z, 1.0);
}`;

// yuv = 1: three planes, Y U V, full-range BT.601 as the sender's cv2 RGB -> I420 made them
const FRAGMENT = `#version 300 es
precision mediump float;
uniform sampler2D tex0, tex1, tex2;
uniform int yuv;
in vec2 texCoord;
out vec4 colour;
void main() {
  if (yuv == 0) { colour = vec4(texture(tex0, texCoord).rgb, 1.0); return; }
  float y = texture(tex0, texCoord).r, u = texture(tex1, texCoord).r - 0.5, v = texture(tex2, texCoord).r - 0.5;
  colour = vec4(clamp(vec3(y + 1.403 * v, y - 0.344 * u - 0.714 * v, y + 1.773 * u), 0.0, 1.0), 1.0);
}`;

function upload(gl, s, cur) {
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  if (!cur.planes) {
    gl.bindTexture(gl.TEXTURE_2D, s.textures[0]);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, cur.image);
    return;
  }
  const { buf, layout, w, h } = cur.planes;
  const sizes = [[w, h], [(w + 1) >> 1, (h + 1) >> 1], [(w + 1) >> 1, (h + 1) >> 1]];
  layout.forEach((plane, i) => {
    gl.bindTexture(gl.TEXTURE_2D, s.textures[i]);
    gl.pixelStorei(gl.UNPACK_ROW_LENGTH, plane.stride);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R8, sizes[i][0], sizes[i][1], 0, gl.RED, gl.UNSIGNED_BYTE, buf, plane.offset);
  });
  gl.pixelStorei(gl.UNPACK_ROW_LENGTH, 0);
}

function initGL(gl) {
  const compile = (type, src) => {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(sh));
    return sh;
  };
  const program = gl.createProgram();
  gl.attachShader(program, compile(gl.VERTEX_SHADER, VERTEX));
  gl.attachShader(program, compile(gl.FRAGMENT_SHADER, FRAGMENT));
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
  const textures = [0, 1, 2].map(() => {
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    return t;
  });
  gl.bindTexture(gl.TEXTURE_2D, null);
  gl.useProgram(program);
  ['tex0', 'tex1', 'tex2'].forEach((name, i) => gl.uniform1i(gl.getUniformLocation(program, name), i));
  gl.useProgram(null);
  return {
    program, textures, vao: gl.createVertexArray(),
    uProj: gl.getUniformLocation(program, 'proj'),
    uQuad: gl.getUniformLocation(program, 'quad'),
    uUV: gl.getUniformLocation(program, 'uv'),
    uYUV: gl.getUniformLocation(program, 'yuv'),
  };
}
