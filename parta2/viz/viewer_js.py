"""The HTML viewer's inline stylesheet and script (``parta2.viz.html`` embeds them).

Kept as Python strings so that they install with the package (no data files).
The script reads the JSON of ``<script type="application/json"
id="parta2-data">`` (see ``parta2.viz.html`` for its fields) and draws it with
WebGL (``gl.POINTS`` with per-vertex colours, boxes as ``gl.LINES``) or, where
WebGL is unavailable (headless browsers without a GPU), with its own 2D-canvas
rasteriser (projected points written into an ImageData with a depth buffer,
box edges as canvas paths). ``?renderer=2d`` / ``?renderer=webgl`` force one.

Camera: an orbit around a target point, z up. Mouse: left-drag orbits,
right- or shift-drag pans, the wheel zooms; keys ``r`` reset, ``t`` top view,
``p`` part colours, ``+``/``-`` point size, ``h`` hides the control panel
(``?panel=0`` starts without it, for clean screenshots).

For tests the page reports on ``<body>``: ``data-renderer`` ("webgl" or "2d"),
``data-points`` (points drawn in the last frame), ``data-draws`` (frames
drawn) and ``data-error`` (the first script error, if any).
"""

CSS = """
html, body { margin: 0; height: 100%; overflow: hidden; background: #101418;
  font: 12px sans-serif; color: #e8e8e8; }
#view, #labels { position: absolute; left: 0; top: 0; width: 100%; height: 100%; }
#labels { pointer-events: none; }
#panel { position: absolute; left: 8px; top: 8px; padding: 6px 8px; max-width: 340px;
  background: rgba(0, 0, 0, 0.6); border-radius: 4px; }
#panel h1 { font-size: 13px; margin: 0 0 4px 0; }
#panel label { display: block; white-space: nowrap; }
#panel .help, #panel .info { color: #a0a0a0; margin-top: 4px; }
.sw { display: inline-block; width: 10px; height: 10px; margin-right: 4px; }
"""

JS = r"""
(function () {
'use strict';
var body = document.body;
window.addEventListener('error', function (e) {
  if (!body.hasAttribute('data-error')) body.setAttribute('data-error', String(e.message));
});
var D = JSON.parse(document.getElementById('parta2-data').textContent);
var params = new URLSearchParams(window.location.search);
var N = D.n;
var pos = new Float32Array(3 * N);
for (var i = 0; i < 3 * N; i++) pos[i] = D.xyz[i] / 100;  // centimetres -> metres

// ---------------------------------------------------------------- colours
function ramp(t) {  // height colour map: blue, cyan, green, yellow, red
  var s = [[0.19, 0.25, 0.85], [0.1, 0.75, 0.9], [0.2, 0.85, 0.3], [0.95, 0.85, 0.2],
           [0.9, 0.2, 0.15]];
  t = Math.min(Math.max(t, 0), 1) * (s.length - 1);
  var k = Math.min(Math.floor(t), s.length - 2), f = t - k, a = s[k], b = s[k + 1];
  return [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f];
}
var colHeight = new Uint8Array(3 * N);
var zlo = D.z_range[0], zhi = D.z_range[1];
for (i = 0; i < N; i++) {
  var c = ramp((pos[3 * i + 2] - zlo) / Math.max(zhi - zlo, 1e-3));
  colHeight[3 * i] = c[0] * 255; colHeight[3 * i + 1] = c[1] * 255; colHeight[3 * i + 2] = c[2] * 255;
}
var colPart = D.part ? new Uint8Array(D.part) : null;
function hex(h) {
  return [parseInt(h.substr(1, 2), 16) / 255, parseInt(h.substr(3, 2), 16) / 255,
          parseInt(h.substr(5, 2), 16) / 255];
}

// ---------------------------------------------------------------- state and UI
var el = function (id) { return document.getElementById(id); };
var S = {};
function reset() {
  S.target = D.target.slice(); S.dist = D.dist; S.az = Math.PI; S.el = 0.65;
}
reset();
S.part = !!colPart; S.gt = true; S.pred = true; S.prop = false; S.minScore = 0; S.size = 2;
if (!colPart) { el('part').disabled = true; el('part').checked = false; }
el('title').textContent = D.title;
el('info').textContent = N + ' points, ' + D.gt.corners.length + ' GT, ' +
  D.pred.corners.length + ' predicted boxes';
document.title = D.title;
function showPanel(on) { el('panel').style.display = on ? '' : 'none'; }
showPanel(params.get('panel') !== '0');

// ---------------------------------------------------------------- matrices (column-major)
function mul(a, b) {
  var o = new Float32Array(16);
  for (var c = 0; c < 4; c++) for (var r = 0; r < 4; r++) {
    var s = 0; for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k]; o[c * 4 + r] = s;
  }
  return o;
}
function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function norm(a) { var l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }
function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
function eye() {
  var ce = Math.cos(S.el);
  return [S.target[0] + S.dist * ce * Math.cos(S.az), S.target[1] + S.dist * ce * Math.sin(S.az),
          S.target[2] + S.dist * Math.sin(S.el)];
}
function axes() {  // camera right / up / back vectors
  var z = norm(sub(eye(), S.target)), x = norm(cross([0, 0, 1], z));
  return [x, cross(z, x), z];
}
function matrix(w, h) {
  var e = eye(), a = axes(), x = a[0], y = a[1], z = a[2];
  var view = new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
                               -dot(x, e), -dot(y, e), -dot(z, e), 1]);
  var f = 1 / Math.tan(25 * Math.PI / 180), near = 0.1, far = 2000;
  var proj = new Float32Array([f * h / w, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1,
                               0, 0, 2 * far * near / (near - far), 0]);
  return mul(proj, view);
}

// ---------------------------------------------------------------- box lines
var EDGES = [0, 1, 1, 2, 2, 3, 3, 0, 4, 5, 5, 6, 6, 7, 7, 4, 0, 4, 1, 5, 2, 6, 3, 7];
function boxLines() {  // -> {pos: Float32Array (2 per segment), col: Float32Array, labels: []}
  var p = [], c = [], labels = [];
  function add(set, colors, show, withLabel) {
    if (!show) return;
    for (var b = 0; b < set.corners.length; b++) {
      if (set.scores && set.scores[b] < S.minScore) continue;
      var k = set.corners[b], rgb = hex(colors[b] || colors[0]);
      var ctr = [0, 0, 0], front = [0, 0, 0];
      for (var j = 0; j < 8; j++) for (var d = 0; d < 3; d++) ctr[d] += k[j][d] / 8;
      [0, 1, 4, 5].forEach(function (j) { for (var d = 0; d < 3; d++) front[d] += k[j][d] / 4; });
      for (var e = 0; e < EDGES.length; e++) { p.push.apply(p, k[EDGES[e]]); c.push.apply(c, rgb); }
      p.push.apply(p, ctr); p.push.apply(p, front); c.push.apply(c, rgb); c.push.apply(c, rgb);
      if (withLabel) {
        var top = [ctr[0], ctr[1], Math.max(k[4][2], k[6][2])];
        var t = (set.labels[b] || '') + (set.scores ? ' ' + set.scores[b].toFixed(2) : '');
        labels.push({p: top, text: t, color: colors[b] || colors[0]});
      }
    }
  }
  add(D.proposals, [D.proposal_color], S.prop, false);
  add(D.gt, [D.gt_color], S.gt, false);
  add(D.pred, D.pred.colors, S.pred, true);
  return {pos: new Float32Array(p), col: new Float32Array(c), labels: labels};
}

// ---------------------------------------------------------------- renderers
var canvas = el('view'), overlay = el('labels'), octx = overlay.getContext('2d');
var BG = [16 / 255, 20 / 255, 24 / 255];

function makeWebGL(cv) {
  var gl = null;
  try {
    gl = cv.getContext('webgl', {antialias: false, preserveDrawingBuffer: true}) ||
         cv.getContext('experimental-webgl', {preserveDrawingBuffer: true});
  } catch (err) { gl = null; }
  if (!gl) return null;
  function shader(type, src) {
    var s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }
  var prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER,
    'attribute vec3 p; attribute vec3 c; uniform mat4 m; uniform float ps; varying vec3 vc;' +
    'void main() { gl_Position = m * vec4(p, 1.0); gl_PointSize = ps; vc = c; }'));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
    'precision mediump float; varying vec3 vc; void main() { gl_FragColor = vec4(vc, 1.0); }'));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
  var aP = gl.getAttribLocation(prog, 'p'), aC = gl.getAttribLocation(prog, 'c');
  var uM = gl.getUniformLocation(prog, 'm'), uS = gl.getUniformLocation(prog, 'ps');
  var bPos = gl.createBuffer(), bHeight = gl.createBuffer(), bPart = gl.createBuffer();
  var bLine = gl.createBuffer(), bLineCol = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, bPos); gl.bufferData(gl.ARRAY_BUFFER, pos, gl.STATIC_DRAW);
  gl.bindBuffer(gl.ARRAY_BUFFER, bHeight); gl.bufferData(gl.ARRAY_BUFFER, colHeight, gl.STATIC_DRAW);
  if (colPart) {
    gl.bindBuffer(gl.ARRAY_BUFFER, bPart); gl.bufferData(gl.ARRAY_BUFFER, colPart, gl.STATIC_DRAW);
  }
  gl.enable(gl.DEPTH_TEST);
  gl.useProgram(prog);
  gl.enableVertexAttribArray(aP); gl.enableVertexAttribArray(aC);
  return {
    name: 'webgl',
    draw: function (m, w, h, lines) {
      gl.viewport(0, 0, w, h);
      gl.clearColor(BG[0], BG[1], BG[2], 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.uniformMatrix4fv(uM, false, m); gl.uniform1f(uS, S.size * (window.devicePixelRatio || 1));
      gl.bindBuffer(gl.ARRAY_BUFFER, bPos); gl.vertexAttribPointer(aP, 3, gl.FLOAT, false, 0, 0);
      gl.bindBuffer(gl.ARRAY_BUFFER, S.part ? bPart : bHeight);
      gl.vertexAttribPointer(aC, 3, gl.UNSIGNED_BYTE, true, 0, 0);
      gl.drawArrays(gl.POINTS, 0, N);
      if (lines.pos.length) {
        gl.bindBuffer(gl.ARRAY_BUFFER, bLine); gl.bufferData(gl.ARRAY_BUFFER, lines.pos, gl.DYNAMIC_DRAW);
        gl.vertexAttribPointer(aP, 3, gl.FLOAT, false, 0, 0);
        gl.bindBuffer(gl.ARRAY_BUFFER, bLineCol); gl.bufferData(gl.ARRAY_BUFFER, lines.col, gl.DYNAMIC_DRAW);
        gl.vertexAttribPointer(aC, 3, gl.FLOAT, false, 0, 0);
        gl.drawArrays(gl.LINES, 0, lines.pos.length / 3);
      }
      return N;
    }
  };
}

function project(m, x, y, z, w, h) {  // -> [px, py, depth] or null behind the camera
  var cw = m[3] * x + m[7] * y + m[11] * z + m[15];
  if (cw < 0.1) return null;
  var cx = m[0] * x + m[4] * y + m[8] * z + m[12], cy = m[1] * x + m[5] * y + m[9] * z + m[13];
  return [(cx / cw * 0.5 + 0.5) * w, (0.5 - cy / cw * 0.5) * h, cw];
}

function make2D(cv) {
  var ctx = cv.getContext('2d');
  if (!ctx) return null;
  var img = null, zbuf = null;
  return {
    name: '2d',
    draw: function (m, w, h, lines) {
      if (!img || img.width !== w || img.height !== h) {
        img = ctx.createImageData(w, h); zbuf = new Float32Array(w * h);
      }
      var px = img.data, col = S.part ? colPart : colHeight, r = Math.max(1, Math.round(S.size));
      for (var q = 0; q < w * h; q++) {
        px[4 * q] = BG[0] * 255; px[4 * q + 1] = BG[1] * 255; px[4 * q + 2] = BG[2] * 255;
        px[4 * q + 3] = 255; zbuf[q] = Infinity;
      }
      var drawn = 0;
      for (var i = 0; i < N; i++) {
        var x = pos[3 * i], y = pos[3 * i + 1], z = pos[3 * i + 2];
        var cw = m[3] * x + m[7] * y + m[11] * z + m[15];
        if (cw < 0.1) continue;
        var sx = Math.floor(((m[0] * x + m[4] * y + m[8] * z + m[12]) / cw * 0.5 + 0.5) * w);
        var sy = Math.floor((0.5 - (m[1] * x + m[5] * y + m[9] * z + m[13]) / cw * 0.5) * h);
        if (sx < 0 || sy < 0 || sx >= w || sy >= h) continue;
        drawn++;
        for (var dy = 0; dy < r; dy++) for (var dx = 0; dx < r; dx++) {
          var u = sx + dx, v = sy + dy;
          if (u >= w || v >= h) continue;
          var o = v * w + u;
          if (cw >= zbuf[o]) continue;
          zbuf[o] = cw;
          px[4 * o] = col[3 * i]; px[4 * o + 1] = col[3 * i + 1]; px[4 * o + 2] = col[3 * i + 2];
        }
      }
      ctx.putImageData(img, 0, 0);
      ctx.lineWidth = 1;
      for (var s = 0; s < lines.pos.length / 6; s++) {
        var a = project(m, lines.pos[6 * s], lines.pos[6 * s + 1], lines.pos[6 * s + 2], w, h);
        var b = project(m, lines.pos[6 * s + 3], lines.pos[6 * s + 4], lines.pos[6 * s + 5], w, h);
        if (!a || !b) continue;
        var lc = lines.col;
        ctx.strokeStyle = 'rgb(' + [lc[6 * s] * 255, lc[6 * s + 1] * 255, lc[6 * s + 2] * 255].map(Math.round) + ')';
        ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      }
      return drawn;
    }
  };
}

var want = params.get('renderer');
var R = null;
if (want !== '2d') {
  try { R = makeWebGL(canvas); } catch (err) { R = null; }
}
if (!R && want !== 'webgl') {
  var fresh = canvas.cloneNode(false);  // a canvas that never had a WebGL context
  canvas.parentNode.replaceChild(fresh, canvas); canvas = fresh;
  R = make2D(canvas);
}
if (!R) throw new Error('no renderer available (renderer=' + want + ')');
body.setAttribute('data-renderer', R.name);
el('renderer').textContent = 'renderer: ' + (R.name === 'webgl' ? 'WebGL' : '2D canvas');

var draws = 0, pending = false;
function draw() {
  pending = false;
  var dpr = window.devicePixelRatio || 1;
  var w = Math.max(1, Math.round(window.innerWidth * dpr)), h = Math.max(1, Math.round(window.innerHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  if (overlay.width !== w || overlay.height !== h) { overlay.width = w; overlay.height = h; }
  var m = matrix(w, h), lines = boxLines();
  var n = R.draw(m, w, h, lines);
  octx.clearRect(0, 0, w, h);
  octx.font = Math.round(11 * dpr) + 'px sans-serif';
  lines.labels.forEach(function (l) {
    var q = project(m, l.p[0], l.p[1], l.p[2], w, h);
    if (q && l.text) { octx.fillStyle = l.color; octx.fillText(l.text, q[0] + 3, q[1] - 3); }
  });
  draws++;
  body.setAttribute('data-points', String(n));
  body.setAttribute('data-draws', String(draws));
}
function redraw() { if (!pending) { pending = true; window.requestAnimationFrame(draw); } }

// ---------------------------------------------------------------- interaction
var drag = null;
canvas.addEventListener('contextmenu', function (e) { e.preventDefault(); });
canvas.addEventListener('mousedown', function (e) {
  drag = {x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey};
});
window.addEventListener('mouseup', function () { drag = null; });
window.addEventListener('mousemove', function (e) {
  if (!drag) return;
  var dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    var a = axes(), k = S.dist * 0.0015;
    for (var d = 0; d < 3; d++) S.target[d] += (-dx * a[0][d] + dy * a[1][d]) * k;
  } else {
    S.az -= dx * 0.006;
    S.el = Math.min(1.559, Math.max(-0.2, S.el + dy * 0.006));
  }
  redraw();
});
canvas.addEventListener('wheel', function (e) {
  e.preventDefault();
  S.dist = Math.min(1500, Math.max(1, S.dist * Math.exp(e.deltaY * 0.001)));
  redraw();
}, {passive: false});
canvas.addEventListener('dblclick', function () { reset(); redraw(); });
window.addEventListener('keydown', function (e) {
  if (e.key === 'r') reset();
  else if (e.key === 't') { S.el = 1.559; S.az = Math.PI; }
  else if (e.key === 'p' && colPart) { S.part = !S.part; el('part').checked = S.part; }
  else if (e.key === '+' || e.key === '=') S.size = Math.min(8, S.size + 1);
  else if (e.key === '-') S.size = Math.max(1, S.size - 1);
  else if (e.key === 'h') { showPanel(el('panel').style.display === 'none'); return; }
  else return;
  redraw();
});
window.addEventListener('resize', redraw);
[['part', 'part'], ['gt', 'gt'], ['pred', 'pred'], ['prop', 'prop']].forEach(function (p) {
  el(p[0]).checked = S[p[1]];
  el(p[0]).addEventListener('change', function () { S[p[1]] = el(p[0]).checked; redraw(); });
});
el('score').addEventListener('input', function () {
  S.minScore = parseFloat(el('score').value); el('scoreval').textContent = S.minScore.toFixed(2);
  redraw();
});
window.parta2View = {state: S, draw: draw, reset: reset};
draw();  // first frame now, not on the next animation frame (headless screenshots)
})();
"""
