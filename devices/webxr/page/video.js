// xrtk's video in the WebXR page: the robot's cameras from /ws/video, decoded with WebCodecs (H.264,
// the stream a headset gets) or, in a browser without an H.264 VideoDecoder, as JPEG pictures
// (createImageBitmap); drawn per eye in XR (left half of a side-by-side picture to eye 0, right half
// to eye 1, a mono picture to both) on a quad in front of the viewer, and into a 2-D preview outside
// XR. The page reports when it received, decoded and drew each frame, so xrtk shows the software part
// of glass-to-glass latency. The socket and the decoder run in a worker (video-worker.js), so the XR
// frame loop never delays a message or a decoded frame. xr.js calls startVideo() once, then drawXR()
// per view and drawPreview() per animation frame outside XR. ?video=jpeg forces the fallback;
// ?camera=NAME picks a camera.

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
  const video = new Video(webgl2 ? gl : null, preview, report);
  video.start(socketUrl(base, token, page), codec, params.get('camera'));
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
  constructor(gl, previewParent, report) {
    this.worker = null;
    this.workerStats = { codec: '', received: 0, decoded: 0, state: 'connecting' };
    this.drawStats = { drawn: 0, drawnXR: 0, drawnPreview: 0, notDrawn: 0 };
    this.latest = null; // {seq, image (VideoFrame or ImageBitmap) or planes, w, h, sbs, drawn}
    this.uploaded = null;
    this.inXR = false;
    this.gl = gl;
    this.glState = gl ? initGL(gl) : null;
    this.preview = makePreview(previewParent);
    // a summary for the tracking socket's page record (xrtk's page list); the per-frame times go on /ws/video
    if (report) setInterval(() => report({ video: this.stats }), 1000);
  }

  get stats() {
    return { ...this.workerStats, ...this.drawStats };
  }

  start(url, codec, camera) {
    this.worker = new Worker(new URL('./video-worker.js', import.meta.url), { type: 'module' });
    this.worker.onmessage = (ev) => this.onWorker(ev.data);
    this.worker.postMessage({ type: 'start', url, codec, camera, planes: false });
  }

  onWorker(m) {
    if (m.type === 'frame') {
      const old = this.latest;
      if (old) {
        if (!old.drawn) {
          this.drawStats.notDrawn++;
          this.worker.postMessage({ type: 'replaced', seq: old.seq });
        }
        if (old.image) old.image.close();
      }
      this.latest = { seq: m.seq, image: m.image, planes: m.planes, w: m.w, h: m.h, sbs: m.sbs, drawn: false };
    } else if (m.type === 'stats') {
      this.workerStats = m.stats;
    } else if (m.type === 'status') {
      this.status(m.text);
    }
  }

  mode(inXR) {
    if (inXR === this.inXR) return;
    this.inXR = inXR; // in XR a software-decoded frame comes as planes (cheap to upload), else as a VideoFrame
    this.worker.postMessage({ type: 'mode', planes: inXR && !!this.glState });
  }

  markDrawn(where) {
    const cur = this.latest;
    if (!cur || cur.drawn) return;
    cur.drawn = true;
    this.worker.postMessage({ type: 'drawn', seq: cur.seq, t: clockUs() });
    this.drawStats.drawn++;
    this.drawStats[where]++;
  }

  // --- XR: one call per view, with the XRWebGLLayer's framebuffer bound --------------------------
  drawXR(gl, view, viewport, eyeIndex) {
    this.mode(true);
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
    this.mode(false);
    const cur = this.latest;
    if (!cur || !cur.image || cur === this.previewed) return; // (planes: the last frames drawn in XR)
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
