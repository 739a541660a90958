/* SimpleRecon mesh viewer: plain WebGL, no dependencies (part of simplerecon, MIT licence).
 * Reads the JSON block <script type="application/json" class="sr-viewer-data"> next to each
 * <canvas class="sr-viewer">: meshes (base64 little-endian Float32 positions, Uint32/Uint16
 * indices, Uint8 RGB colours), the camera path and keyframe frustums as line lists.
 * Mouse: left drag orbit, right / shift drag pan, wheel zoom, double click reset.
 * Touch: one finger orbit, two fingers pinch zoom and pan.
 * After the first frame is drawn: document.body.dataset.meshLoaded = "true".
 */
(function () {
  "use strict";

  function b64bytes(s) {
    var bin = atob(s), n = bin.length, out = new Uint8Array(n);
    for (var i = 0; i < n; i++) out[i] = bin.charCodeAt(i);
    return out;
  }
  function typed(s, Type) {
    var b = b64bytes(s);
    return new Type(b.buffer, 0, b.byteLength / Type.BYTES_PER_ELEMENT);
  }

  // --- small vector / matrix helpers (column-major 4x4) ---
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
  function scale(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function norm(a) { var l = Math.sqrt(dot(a, a)) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }
  function lookAt(eye, target, up) {
    var z = norm(sub(eye, target)), x = norm(cross(up, z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
      -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
  }
  function perspective(fovy, aspect, near, far) {
    var f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
  }
  function mul(a, b) {
    var o = new Array(16);
    for (var c = 0; c < 4; c++) for (var r = 0; r < 4; r++) {
      var s = 0;
      for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  }

  var VS = "attribute vec3 p; attribute vec3 n; attribute vec3 c; uniform mat4 mvp; uniform mat4 mv;" +
    "varying vec3 vn; varying vec3 vc; void main(){ gl_Position = mvp * vec4(p, 1.0);" +
    "vn = (mv * vec4(n, 0.0)).xyz; vc = c; gl_PointSize = 4.0; }";
  var FS = "precision mediump float; varying vec3 vn; varying vec3 vc; uniform float lit; uniform vec3 tint;" +
    "void main(){ vec3 base = vc * tint; if (lit < 0.5) { gl_FragColor = vec4(base, 1.0); return; }" +
    "vec3 nn = normalize(vn); float d = abs(nn.z); float l = 0.35 + 0.65 * d;" +
    "gl_FragColor = vec4(base * l, 1.0); }";

  function compile(gl, type, src) {
    var s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }

  function vertexNormals(pos, idx) {
    var nv = pos.length / 3, nrm = new Float32Array(pos.length);
    for (var f = 0; f < idx.length; f += 3) {
      var a = idx[f] * 3, b = idx[f + 1] * 3, c = idx[f + 2] * 3;
      var ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
      var vx = pos[c] - pos[a], vy = pos[c + 1] - pos[a + 1], vz = pos[c + 2] - pos[a + 2];
      var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      nrm[a] += nx; nrm[a + 1] += ny; nrm[a + 2] += nz;
      nrm[b] += nx; nrm[b + 1] += ny; nrm[b + 2] += nz;
      nrm[c] += nx; nrm[c + 1] += ny; nrm[c + 2] += nz;
    }
    for (var i = 0; i < nv; i++) {
      var j = i * 3, l = Math.sqrt(nrm[j] * nrm[j] + nrm[j + 1] * nrm[j + 1] + nrm[j + 2] * nrm[j + 2]) || 1;
      nrm[j] /= l; nrm[j + 1] /= l; nrm[j + 2] /= l;
    }
    return nrm;
  }

  function Viewer(canvas, data) {
    var gl = canvas.getContext("webgl", { antialias: true, preserveDrawingBuffer: true }) ||
      canvas.getContext("experimental-webgl", { preserveDrawingBuffer: true });
    if (!gl) throw new Error("WebGL is not available in this browser");
    this.gl = gl;
    this.canvas = canvas;
    this.uint = !!gl.getExtension("OES_element_index_uint");
    var prog = gl.createProgram();
    gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VS));
    gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    this.prog = prog;
    this.loc = {
      p: gl.getAttribLocation(prog, "p"), n: gl.getAttribLocation(prog, "n"), c: gl.getAttribLocation(prog, "c"),
      mvp: gl.getUniformLocation(prog, "mvp"), mv: gl.getUniformLocation(prog, "mv"),
      lit: gl.getUniformLocation(prog, "lit"), tint: gl.getUniformLocation(prog, "tint")
    };
    this.items = [];
    var self = this;
    (data.meshes || []).forEach(function (m) { self.items.push(self.meshItem(m)); });
    (data.lines || []).forEach(function (l) { self.items.push(self.lineItem(l)); });
    this.up = norm(data.up || [0, 0, 1]);
    this.center = data.center || [0, 0, 0];
    this.radius = data.radius || 1;
    this.useColor = true;
    this.reset();
    this.bindInput();
    this.drawn = false;
    this.request();
  }

  Viewer.prototype.buffer = function (arr, target) {
    var gl = this.gl, b = gl.createBuffer();
    gl.bindBuffer(target || gl.ARRAY_BUFFER, b);
    gl.bufferData(target || gl.ARRAY_BUFFER, arr, gl.STATIC_DRAW);
    return b;
  };

  Viewer.prototype.meshItem = function (m) {
    var gl = this.gl, pos = typed(m.positions, Float32Array);
    var idx = m.index_type === "uint16" ? typed(m.indices, Uint16Array) : typed(m.indices, Uint32Array);
    if (idx instanceof Uint32Array && !this.uint) throw new Error("this browser cannot draw meshes over 65536 vertices");
    var nv = pos.length / 3, col;
    if (m.colors) {
      var c8 = b64bytes(m.colors);
      col = new Float32Array(nv * 3);
      for (var i = 0; i < nv * 3; i++) col[i] = c8[i] / 255;
    }
    return {
      kind: "mesh", name: m.name, visible: m.visible !== false, hasColor: !!m.colors,
      pos: this.buffer(pos), nrm: this.buffer(vertexNormals(pos, idx)), col: col ? this.buffer(col) : null,
      idx: this.buffer(idx, gl.ELEMENT_ARRAY_BUFFER), count: idx.length,
      itype: idx instanceof Uint16Array ? gl.UNSIGNED_SHORT : gl.UNSIGNED_INT,
      tint: m.tint || [0.78, 0.78, 0.8]
    };
  };

  Viewer.prototype.lineItem = function (l) {
    var pos = typed(l.positions, Float32Array);
    return {
      kind: "lines", name: l.name, visible: l.visible !== false, strip: !!l.strip, pos: this.buffer(pos),
      count: pos.length / 3, tint: l.color || [1, 0.5, 0], points: !!l.points
    };
  };

  Viewer.prototype.reset = function () {
    this.yaw = 0.8; this.pitch = 0.9; this.dist = 2.0 * this.radius; this.target = this.center.slice();
    this.request();
  };

  Viewer.prototype.basis = function () {
    var up = this.up, ref = Math.abs(up[2]) < 0.9 ? [0, 0, 1] : [1, 0, 0];
    var e1 = norm(cross(ref, up)), e2 = cross(up, e1);
    return [e1, e2, up];
  };

  Viewer.prototype.eye = function () {
    var b = this.basis(), cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    var dir = add(add(scale(b[0], cp * Math.cos(this.yaw)), scale(b[1], cp * Math.sin(this.yaw))), scale(b[2], sp));
    return add(this.target, scale(dir, this.dist));
  };

  Viewer.prototype.pan = function (dx, dy) {
    var eye = this.eye(), f = norm(sub(this.target, eye)), r = norm(cross(f, this.up)), u = cross(r, f);
    var s = this.dist * 0.0015;
    this.target = add(this.target, add(scale(r, -dx * s), scale(u, dy * s)));
  };

  Viewer.prototype.request = function () {
    var self = this;
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(function () { self.pending = false; self.draw(); });
  };

  Viewer.prototype.draw = function () {
    var gl = this.gl, c = this.canvas, dpr = window.devicePixelRatio || 1;
    var w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(0.96, 0.96, 0.97, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);
    gl.useProgram(this.prog);
    var mv = lookAt(this.eye(), this.target, this.up);
    var near = Math.max(this.dist - 4 * this.radius, this.dist * 0.01, 1e-3);
    var proj = perspective(0.9, w / h, near, this.dist + 4 * this.radius);
    var mvp = mul(proj, mv), L = this.loc;
    gl.uniformMatrix4fv(L.mvp, false, new Float32Array(mvp));
    gl.uniformMatrix4fv(L.mv, false, new Float32Array(mv));
    for (var i = 0; i < this.items.length; i++) {
      var it = this.items[i];
      if (!it.visible) continue;
      gl.bindBuffer(gl.ARRAY_BUFFER, it.pos);
      gl.enableVertexAttribArray(L.p);
      gl.vertexAttribPointer(L.p, 3, gl.FLOAT, false, 0, 0);
      if (it.kind === "mesh") {
        gl.bindBuffer(gl.ARRAY_BUFFER, it.nrm);
        gl.enableVertexAttribArray(L.n);
        gl.vertexAttribPointer(L.n, 3, gl.FLOAT, false, 0, 0);
        if (it.col && this.useColor) {
          gl.bindBuffer(gl.ARRAY_BUFFER, it.col);
          gl.enableVertexAttribArray(L.c);
          gl.vertexAttribPointer(L.c, 3, gl.FLOAT, false, 0, 0);
          gl.uniform3f(L.tint, 1, 1, 1);
        } else {
          gl.disableVertexAttribArray(L.c);
          gl.vertexAttrib3f(L.c, 1, 1, 1);
          gl.uniform3fv(L.tint, it.tint);
        }
        gl.uniform1f(L.lit, 1);
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, it.idx);
        gl.drawElements(gl.TRIANGLES, it.count, it.itype, 0);
      } else {
        gl.disableVertexAttribArray(L.n);
        gl.disableVertexAttribArray(L.c);
        gl.vertexAttrib3f(L.n, 0, 0, 1);
        gl.vertexAttrib3f(L.c, 1, 1, 1);
        gl.uniform3fv(L.tint, it.tint);
        gl.uniform1f(L.lit, 0);
        gl.drawArrays(it.points ? gl.POINTS : (it.strip ? gl.LINE_STRIP : gl.LINES), 0, it.count);
      }
    }
    if (!this.drawn) {
      this.drawn = true;
      document.body.dataset.meshLoaded = "true";
    }
  };

  Viewer.prototype.bindInput = function () {
    var self = this, c = this.canvas, last = null, mode = null, touches = null;
    c.addEventListener("contextmenu", function (e) { e.preventDefault(); });
    c.addEventListener("mousedown", function (e) {
      mode = (e.button === 2 || e.shiftKey) ? "pan" : "orbit";
      last = [e.clientX, e.clientY];
      e.preventDefault();
    });
    window.addEventListener("mouseup", function () { mode = null; });
    window.addEventListener("mousemove", function (e) {
      if (!mode) return;
      var dx = e.clientX - last[0], dy = e.clientY - last[1];
      last = [e.clientX, e.clientY];
      self.move(mode, dx, dy);
    });
    c.addEventListener("wheel", function (e) {
      e.preventDefault();
      self.zoom(Math.exp(e.deltaY * 0.001));
    }, { passive: false });
    c.addEventListener("dblclick", function () { self.reset(); });
    function tlist(e) {
      var out = [];
      for (var i = 0; i < e.touches.length; i++) out.push([e.touches[i].clientX, e.touches[i].clientY]);
      return out;
    }
    c.addEventListener("touchstart", function (e) { e.preventDefault(); touches = tlist(e); }, { passive: false });
    c.addEventListener("touchmove", function (e) {
      e.preventDefault();
      var t = tlist(e);
      if (touches && t.length === 1 && touches.length === 1) {
        self.move("orbit", t[0][0] - touches[0][0], t[0][1] - touches[0][1]);
      } else if (touches && t.length >= 2 && touches.length >= 2) {
        var d0 = Math.hypot(touches[0][0] - touches[1][0], touches[0][1] - touches[1][1]);
        var d1 = Math.hypot(t[0][0] - t[1][0], t[0][1] - t[1][1]);
        if (d1 > 0) self.zoom(d0 / d1);
        self.move("pan", (t[0][0] + t[1][0] - touches[0][0] - touches[1][0]) / 2,
          (t[0][1] + t[1][1] - touches[0][1] - touches[1][1]) / 2);
      }
      touches = t;
    }, { passive: false });
    c.addEventListener("touchend", function (e) { touches = tlist(e); });
    window.addEventListener("resize", function () { self.request(); });
  };

  Viewer.prototype.move = function (mode, dx, dy) {
    if (mode === "orbit") {
      this.yaw -= dx * 0.008;
      this.pitch = Math.max(-1.55, Math.min(1.55, this.pitch + dy * 0.008));
    } else {
      this.pan(dx, dy);
    }
    this.request();
  };

  Viewer.prototype.zoom = function (f) {
    this.dist = Math.max(this.radius * 0.02, Math.min(this.radius * 50, this.dist * f));
    this.request();
  };

  function controls(root, viewer) {
    var box = root.querySelector(".sr-viewer-controls");
    if (!box) return;
    viewer.items.forEach(function (it) {
      var lab = document.createElement("label"), cb = document.createElement("input");
      cb.type = "checkbox"; cb.checked = it.visible;
      cb.addEventListener("change", function () { it.visible = cb.checked; viewer.request(); });
      lab.appendChild(cb); lab.appendChild(document.createTextNode(" " + it.name));
      box.appendChild(lab);
    });
    if (viewer.items.some(function (it) { return it.hasColor; })) {
      var lab = document.createElement("label"), cb = document.createElement("input");
      cb.type = "checkbox"; cb.checked = true;
      cb.addEventListener("change", function () { viewer.useColor = cb.checked; viewer.request(); });
      lab.appendChild(cb); lab.appendChild(document.createTextNode(" vertex colours"));
      box.appendChild(lab);
    }
    var btn = document.createElement("button");
    btn.textContent = "reset view";
    btn.addEventListener("click", function () { viewer.reset(); });
    box.appendChild(btn);
  }

  function start() {
    var roots = document.querySelectorAll(".sr-viewer-root");
    for (var i = 0; i < roots.length; i++) {
      var root = roots[i], canvas = root.querySelector("canvas.sr-viewer");
      if (root.viewer || root.dataset.started) continue;
      root.dataset.started = "1";
      var script = root.querySelector("script.sr-viewer-data");
      try {
        var viewer = new Viewer(canvas, JSON.parse(script.textContent));
        controls(root, viewer);
        root.viewer = viewer;
      } catch (err) {
        var msg = root.querySelector(".sr-viewer-error");
        if (msg) msg.textContent = "The 3D viewer could not start: " + err.message;
        document.body.dataset.meshLoaded = "error";
        console.warn("simplerecon viewer: " + err.message);
      }
    }
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
