// nficp result viewer: a small WebGL renderer, no dependency. Reads the JSON in #nficp-data (written by
// viewer/page.py), draws the registered mesh (per-vertex colours from one colour map, headlight shading)
// and the scan's points, and fills the side panel (legend, quality, timings). Sets body[data-status] to
// "drawn" after the first frame, or "error" with the message in #status.
(function () {
  'use strict';
  var statusEl = document.getElementById('status');
  function fail(msg) {
    document.body.dataset.status = 'error';
    statusEl.textContent = msg;
    statusEl.hidden = false;
  }
  window.addEventListener('error', function (e) { fail('error: ' + e.message); });

  // Good (blue) to bad (red): RdYlBu, reversed.
  var STOPS = [[0.0, [44, 123, 182]], [0.25, [171, 217, 233]], [0.5, [255, 255, 191]],
               [0.75, [253, 174, 97]], [1.0, [215, 25, 28]]];
  function colourAt(t) {
    t = Math.min(1, Math.max(0, t));
    for (var i = 1; i < STOPS.length; i++) {
      if (t <= STOPS[i][0]) {
        var a = STOPS[i - 1], b = STOPS[i], u = (t - a[0]) / (b[0] - a[0]);
        return [0, 1, 2].map(function (k) { return a[1][k] + u * (b[1][k] - a[1][k]); });
      }
    }
    return STOPS[STOPS.length - 1][1].slice();
  }

  function decode(b64, Type) {
    var bin = atob(b64), bytes = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  function el(tag, text, cls) {
    var e = document.createElement(tag);
    if (text !== undefined) e.textContent = text;
    if (cls) e.className = cls;
    return e;
  }
  function fmt(v) {
    if (typeof v === 'boolean') return v ? 'yes' : 'no';
    if (typeof v !== 'number') return String(v);
    if (Math.abs(v) >= 100 || Number.isInteger(v)) return String(Math.round(v * 10) / 10);
    return String(Number(v.toPrecision(3)));
  }
  function table(rows) {
    var t = el('table');
    rows.forEach(function (r) {
      var tr = el('tr');
      tr.appendChild(el('th', r[0]));
      tr.appendChild(el('td', r[1], r[2]));
      t.appendChild(tr);
    });
    return t;
  }
  function flatten(obj, prefix, out) {
    Object.keys(obj).forEach(function (k) {
      var v = obj[k], name = prefix ? prefix + ' ' + k : k;
      if (v && typeof v === 'object') flatten(v, name, out); else out.push([name, v]);
    });
    return out;
  }

  var data = JSON.parse(document.getElementById('nficp-data').textContent);
  var params = new URLSearchParams(location.hash.slice(1));
  var col = data.colour;

  // --- panel ---------------------------------------------------------------------------------------
  document.getElementById('title').textContent = data.title;
  var legend = document.getElementById('legend');
  legend.appendChild(el('h2', 'mesh colour: ' + col.label + (col.unit ? ' (' + col.unit + ')' : '')));
  var bar = el('div', undefined, 'bar');
  bar.style.background = 'linear-gradient(to right, ' + STOPS.map(function (s) {
    return 'rgb(' + s[1].join(',') + ') ' + (s[0] * 100) + '%';
  }).join(', ') + ')';
  legend.appendChild(bar);
  var ticks = el('div', undefined, 'ticks');
  var lo = col.higher_is_better ? col.max : col.min, hi = col.higher_is_better ? col.min : col.max;
  [lo, (lo + hi) / 2, hi].forEach(function (v, i) {
    ticks.appendChild(el('span', fmt(v) + (i === 2 && !col.higher_is_better ? '+' : '') + (col.unit ? ' ' + col.unit : '')));
  });
  legend.appendChild(ticks);
  legend.appendChild(el('p', col.higher_is_better ? 'blue: sure, red: unsure' : 'blue: on the scan, red: far from it', 'note'));
  if (col.stats) legend.appendChild(table(Object.keys(col.stats).map(function (k) {
    return [k.replace('_mm', '') + ' distance', fmt(col.stats[k]) + ' mm'];
  })));

  var q = data.quality, qs = document.getElementById('quality');
  qs.appendChild(el('h2', 'quality'));
  if (Object.keys(q).length) {
    var rows = [];
    if ('ok' in q) rows.push(['verdict', q.ok ? 'ok' : 'check it', q.ok ? 'ok' : 'bad']);
    Object.keys(q).forEach(function (k) {
      if (k === 'ok') return;
      var v = q[k];
      if (k.slice(-2) === '_m') rows.push([k.slice(0, -2).replace(/_/g, ' '), fmt(v * 1000) + ' mm']);
      else if (typeof v === 'number' && v >= 0 && v <= 1) rows.push([k.replace(/_/g, ' '), fmt(v * 100) + ' %']);
      else rows.push([k.replace(/_/g, ' '), fmt(v)]);
    });
    qs.appendChild(table(rows));
  } else qs.appendChild(el('p', 'no quality score in this result', 'note'));

  var ts = document.getElementById('timings');
  ts.appendChild(el('h2', 'stage timings (s)'));
  ts.appendChild(table(flatten(data.timings, '', []).map(function (r) { return [r[0], fmt(r[1])]; })));
  var info = document.getElementById('info');
  info.appendChild(table(Object.keys(data.info).map(function (k) { return [k, String(data.info[k])]; })
    .concat([['scan points', data.scan.points + (data.scan.shown < data.scan.points ? ' (' + data.scan.shown + ' shown)' : '')],
             ['mesh', data.mesh.vertices + ' vertices, ' + data.mesh.triangles + ' triangles']])));

  var show = {scan: params.get('scan') !== '0', mesh: params.get('mesh') !== '0'};
  var toggles = document.getElementById('toggles');
  ['mesh', 'scan'].forEach(function (name) {
    var label = el('label'), box = el('input');
    box.type = 'checkbox'; box.checked = show[name];
    box.addEventListener('change', function () { show[name] = box.checked; draw(); });
    label.appendChild(box);
    label.appendChild(document.createTextNode(' ' + (name === 'scan' ? 'scan points' : 'registered mesh')));
    toggles.appendChild(label);
  });

  // --- geometry ------------------------------------------------------------------------------------
  var pos = decode(data.mesh.positions, Float32Array), faces = decode(data.mesh.faces, Uint32Array);
  var values = decode(data.mesh.values, Float32Array);
  var scan = decode(data.scan.positions, Float32Array), clutter = decode(data.scan.clutter, Uint8Array);
  var nv = pos.length / 3, normals = new Float32Array(pos.length), colours = new Float32Array(pos.length);
  for (var f = 0; f < faces.length; f += 3) {
    var a = 3 * faces[f], b = 3 * faces[f + 1], c = 3 * faces[f + 2];
    var ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
    var vx = pos[c] - pos[a], vy = pos[c + 1] - pos[a + 1], vz = pos[c + 2] - pos[a + 2];
    var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    [a, b, c].forEach(function (i) { normals[i] += nx; normals[i + 1] += ny; normals[i + 2] += nz; });
  }
  for (var i = 0; i < nv; i++) {
    var t = (values[i] - col.min) / (col.max - col.min);
    var rgb = colourAt(col.higher_is_better ? 1 - t : t);
    for (var k = 0; k < 3; k++) colours[3 * i + k] = rgb[k] / 255;
  }
  var scanColours = new Float32Array(scan.length);
  for (i = 0; i < clutter.length; i++) {
    var sc = clutter[i] ? [0.86, 0.55, 0.86] : [0.72, 0.74, 0.77];
    scanColours.set(sc, 3 * i);
  }
  var lo3 = [Infinity, Infinity, Infinity], hi3 = [-Infinity, -Infinity, -Infinity];
  [pos, scan].forEach(function (arr) {
    for (var j = 0; j < arr.length; j += 3) for (var k2 = 0; k2 < 3; k2++) {
      lo3[k2] = Math.min(lo3[k2], arr[j + k2]); hi3[k2] = Math.max(hi3[k2], arr[j + k2]);
    }
  });
  var centre = [0, 1, 2].map(function (k) { return (lo3[k] + hi3[k]) / 2; });
  var radius = 0.5 * Math.hypot(hi3[0] - lo3[0], hi3[1] - lo3[1], hi3[2] - lo3[2]) || 1;

  // --- WebGL ---------------------------------------------------------------------------------------
  var canvas = document.getElementById('view');
  var gl = canvas.getContext('webgl', {antialias: true, preserveDrawingBuffer: true});
  if (!gl) { fail('this browser has no WebGL: the viewer cannot draw'); return; }
  if (!gl.getExtension('OES_element_index_uint')) { fail('WebGL without 32-bit indices: cannot draw the mesh'); return; }

  function program(vs, fs) {
    var p = gl.createProgram();
    [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]].forEach(function (s) {
      var sh = gl.createShader(s[0]);
      gl.shaderSource(sh, s[1]); gl.compileShader(sh);
      if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(sh));
      gl.attachShader(p, sh);
    });
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }
  var meshProg = program(
    'attribute vec3 p; attribute vec3 n; attribute vec3 c; uniform mat4 mvp; varying vec3 vc; varying vec3 vn; varying vec3 vp;' +
    'void main() { vc = c; vn = n; vp = p; gl_Position = mvp * vec4(p, 1.0); }',
    'precision mediump float; varying vec3 vc; varying vec3 vn; varying vec3 vp; uniform vec3 eye;' +
    'void main() { float d = abs(dot(normalize(vn), normalize(eye - vp))); gl_FragColor = vec4(vc * (0.35 + 0.65 * d), 1.0); }');
  var pointProg = program(
    'attribute vec3 p; attribute vec3 c; uniform mat4 mvp; uniform float size; varying vec3 vc;' +
    'void main() { vc = c; gl_Position = mvp * vec4(p, 1.0); gl_PointSize = size; }',
    'precision mediump float; varying vec3 vc; void main() { gl_FragColor = vec4(vc, 1.0); }');

  function buffer(target, arr) {
    var b = gl.createBuffer();
    gl.bindBuffer(target, b); gl.bufferData(target, arr, gl.STATIC_DRAW);
    return b;
  }
  var bufs = {pos: buffer(gl.ARRAY_BUFFER, pos), nrm: buffer(gl.ARRAY_BUFFER, normals),
              col: buffer(gl.ARRAY_BUFFER, colours), idx: buffer(gl.ELEMENT_ARRAY_BUFFER, faces),
              scan: buffer(gl.ARRAY_BUFFER, scan), scol: buffer(gl.ARRAY_BUFFER, scanColours)};
  function attrib(prog, name, buf) {
    var loc = gl.getAttribLocation(prog, name);
    if (loc < 0) return;
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
  }

  // --- camera: orbit around the centre, +Y up -------------------------------------------------------
  var cam;
  function reset() { cam = {yaw: 0.5, pitch: 0.15, dist: 2.6 * radius, target: centre.slice()}; }
  reset();
  function mul(a, b) {  // column-major 4x4
    var o = new Float32Array(16);
    for (var c2 = 0; c2 < 4; c2++) for (var r = 0; r < 4; r++) {
      var s = 0;
      for (var k3 = 0; k3 < 4; k3++) s += a[k3 * 4 + r] * b[c2 * 4 + k3];
      o[c2 * 4 + r] = s;
    }
    return o;
  }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function norm(a) { var l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function eyeOf() {
    var cp = Math.cos(cam.pitch);
    return [cam.target[0] + cam.dist * cp * Math.sin(cam.yaw), cam.target[1] + cam.dist * Math.sin(cam.pitch),
            cam.target[2] + cam.dist * cp * Math.cos(cam.yaw)];
  }
  function axes() {
    var z = norm(sub(eyeOf(), cam.target)), x = norm(cross([0, 1, 0], z));
    return {x: x, y: cross(z, x), z: z};
  }
  function matrices() {
    var eye = eyeOf(), ax = axes();
    var view = new Float32Array([ax.x[0], ax.y[0], ax.z[0], 0, ax.x[1], ax.y[1], ax.z[1], 0, ax.x[2], ax.y[2], ax.z[2], 0,
                                 -dot(ax.x, eye), -dot(ax.y, eye), -dot(ax.z, eye), 1]);
    var aspect = canvas.width / Math.max(1, canvas.height), fov = 0.7, near = cam.dist / 100, far = cam.dist + 4 * radius;
    var f2 = 1 / Math.tan(fov / 2);
    var proj = new Float32Array([f2 / aspect, 0, 0, 0, 0, f2, 0, 0, 0, 0, (far + near) / (near - far), -1,
                                 0, 0, 2 * far * near / (near - far), 0]);
    return {mvp: mul(proj, view), eye: eye};
  }

  function resize() {
    var dpr = window.devicePixelRatio || 1, w = Math.round(canvas.clientWidth * dpr), h = Math.round(canvas.clientHeight * dpr);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  }
  function draw() {
    resize();
    var m = matrices();
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.125, 0.141, 0.169, 1);
    gl.enable(gl.DEPTH_TEST);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (show.mesh) {
      gl.useProgram(meshProg);
      attrib(meshProg, 'p', bufs.pos); attrib(meshProg, 'n', bufs.nrm); attrib(meshProg, 'c', bufs.col);
      gl.uniformMatrix4fv(gl.getUniformLocation(meshProg, 'mvp'), false, m.mvp);
      gl.uniform3fv(gl.getUniformLocation(meshProg, 'eye'), m.eye);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, bufs.idx);
      gl.drawElements(gl.TRIANGLES, faces.length, gl.UNSIGNED_INT, 0);
    }
    if (show.scan && scan.length) {
      gl.useProgram(pointProg);
      attrib(pointProg, 'p', bufs.scan); attrib(pointProg, 'c', bufs.scol);
      gl.uniformMatrix4fv(gl.getUniformLocation(pointProg, 'mvp'), false, m.mvp);
      gl.uniform1f(gl.getUniformLocation(pointProg, 'size'), Math.max(1.5, 2 * (window.devicePixelRatio || 1)));
      gl.drawArrays(gl.POINTS, 0, scan.length / 3);
    }
    var err = gl.getError();
    if (err !== gl.NO_ERROR) { fail('WebGL error ' + err); return; }
    if (document.body.dataset.status !== 'error') {
      document.body.dataset.status = 'drawn';
      document.body.dataset.triangles = String(show.mesh ? faces.length / 3 : 0);
    }
  }
  var pending = false;
  function redraw() { if (!pending) { pending = true; requestAnimationFrame(function () { pending = false; draw(); }); } }

  // --- interaction: drag to orbit, shift/right-drag to pan, wheel to zoom, double-click to reset -----
  var drag = null;
  canvas.addEventListener('contextmenu', function (e) { e.preventDefault(); });
  canvas.addEventListener('pointerdown', function (e) {
    drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2};
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener('pointerup', function () { drag = null; });
  canvas.addEventListener('pointermove', function (e) {
    if (!drag) return;
    var dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      var ax = axes(), s = cam.dist / canvas.clientHeight;
      for (var k4 = 0; k4 < 3; k4++) cam.target[k4] += s * (-dx * ax.x[k4] + dy * ax.y[k4]);
    } else {
      cam.yaw -= dx * 0.008;
      cam.pitch = Math.max(-1.55, Math.min(1.55, cam.pitch + dy * 0.008));
    }
    redraw();
  });
  canvas.addEventListener('wheel', function (e) {
    e.preventDefault();
    cam.dist = Math.max(radius * 0.05, Math.min(radius * 20, cam.dist * Math.exp(e.deltaY * 0.001)));
    redraw();
  }, {passive: false});
  canvas.addEventListener('dblclick', function () { reset(); redraw(); });
  window.addEventListener('resize', redraw);
  draw();
})();
