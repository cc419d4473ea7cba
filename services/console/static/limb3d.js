"use strict";
// The bed page's live 3D view of the patient (the paper's avatar): plain WebGL 1, no library.
// Every segment is a box chained at its proximal joint and turned by its segment orientation
// as fusion publishes it (quaternion w, x, y, z: segment frame -> ENU; ISB segment frames,
// X anterior, Y towards proximal, Z to the right; docs/architecture.md). Segments without data
// hang in the calibration pose, in grey. Drag to orbit, pinch or wheel to zoom.
// `Limb3D.create(canvas)` returns null where WebGL is not available (the page then draws 2D).

const Limb3D = (() => {
  // --- small column-major 4x4 / 3x3 math --------------------------------------------------
  function quatMatrix(q) { // rotation matrix (row-major rows) of a unit quaternion w, x, y, z
    let [w, x, y, z] = q;
    const n = Math.hypot(w, x, y, z) || 1;
    w /= n; x /= n; y /= n; z /= n;
    return [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ];
  }
  const apply = (R, v) => [0, 1, 2].map((i) => R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2]);
  const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
  const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const n = Math.hypot(...a) || 1; return scale(a, 1 / n); };
  function mul(a, b) { // 4x4, column-major
    const o = new Float32Array(16);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  }
  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  }
  function lookAt(eye, target, up) {
    const zc = norm(add(eye, scale(target, -1))), xc = norm(cross(up, zc)), yc = cross(zc, xc);
    const d = (a) => -(a[0] * eye[0] + a[1] * eye[1] + a[2] * eye[2]);
    return new Float32Array([xc[0], yc[0], zc[0], 0, xc[1], yc[1], zc[1], 0, xc[2], yc[2], zc[2], 0, d(xc), d(yc), d(zc), 1]);
  }
  // A box: rotation R (rows), local sizes, centre c (world) -> model matrix and normal matrix.
  function boxMatrices(R, size, c) {
    const m = new Float32Array(16), n = new Float32Array(9);
    for (let col = 0; col < 3; col++) for (let row = 0; row < 3; row++) {
      m[col * 4 + row] = R[row][col] * size[col];
      n[col * 3 + row] = R[row][col] / size[col];
    }
    m[12] = c[0]; m[13] = c[1]; m[14] = c[2]; m[15] = 1;
    return [m, n];
  }

  // --- geometry ---------------------------------------------------------------------------
  function cube() { // unit cube about the origin: position, normal, and 1 on the +X (anterior) face
    const out = [];
    const faces = [[0, 1], [0, -1], [1, 1], [1, -1], [2, 1], [2, -1]];
    for (const [axis, sgn] of faces) {
      const u = (axis + 1) % 3, v = (axis + 2) % 3;
      const corner = (a, b) => { const p = [0, 0, 0]; p[axis] = 0.5 * sgn; p[u] = a * 0.5; p[v] = b * 0.5; return p; };
      const nrm = [0, 0, 0]; nrm[axis] = sgn;
      const quad = sgn > 0 ? [[-1, -1], [1, -1], [1, 1], [-1, -1], [1, 1], [-1, 1]] : [[-1, -1], [1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]];
      for (const [a, b] of quad) out.push(...corner(a, b), ...nrm, axis === 0 && sgn > 0 ? 1 : 0);
    }
    return new Float32Array(out);
  }
  function sphere(rings = 8, sectors = 12) { // unit-diameter sphere
    const out = [];
    const pt = (i, j) => {
      const th = Math.PI * i / rings, ph = 2 * Math.PI * j / sectors;
      return [Math.sin(th) * Math.cos(ph), Math.sin(th) * Math.sin(ph), Math.cos(th)];
    };
    for (let i = 0; i < rings; i++) for (let j = 0; j < sectors; j++) {
      const a = pt(i, j), b = pt(i + 1, j), c = pt(i + 1, j + 1), d = pt(i, j + 1);
      for (const p of [a, b, c, a, c, d]) out.push(...scale(p, 0.5), ...p, 0);
    }
    return new Float32Array(out);
  }
  function grid(half = 1.0, step = 0.25) { // the floor, z = 0
    const out = [];
    for (let v = -half; v <= half + 1e-9; v += step) {
      out.push(v, -half, 0, 0, 0, 1, 0, v, half, 0, 0, 0, 1, 0);
      out.push(-half, v, 0, 0, 0, 1, 0, half, v, 0, 0, 0, 1, 0);
    }
    return new Float32Array(out);
  }

  const VS = `attribute vec3 aPos; attribute vec3 aNrm; attribute float aFront;
    uniform mat4 uMvp; uniform mat4 uModel; uniform mat3 uNrm;
    varying vec3 vNrm; varying float vFront;
    void main() { vNrm = uNrm * aNrm; vFront = aFront; gl_Position = uMvp * uModel * vec4(aPos, 1.0); }`;
  const FS = `precision mediump float;
    uniform vec3 uColor; uniform float uLit; uniform vec3 uLight; varying vec3 vNrm; varying float vFront;
    void main() {
      vec3 c = mix(uColor, vec3(1.0), 0.35 * vFront);
      float l = 0.45 + 0.55 * max(dot(normalize(vNrm), uLight), 0.0);
      gl_FragColor = vec4(mix(c, c * l, uLit), 1.0);
    }`;

  // Segment sizes (m): length along the direction it runs from its proximal joint (its frame),
  // and the box's size across it (anterior X, lateral Z).
  const LIMB = {
    upper_arm: { len: 0.30, dir: [0, -1, 0], x: 0.09, z: 0.09 },
    forearm: { len: 0.26, dir: [0, -1, 0], x: 0.075, z: 0.075 },
    hand: { len: 0.18, dir: [0, -1, 0], x: 0.08, z: 0.03 }, // palm to the body in the pose
    thigh: { len: 0.44, dir: [0, -1, 0], x: 0.13, z: 0.13 },
    shank: { len: 0.42, dir: [0, -1, 0], x: 0.10, z: 0.10 },
    foot: { len: 0.20, dir: [1, 0, 0], y: 0.06, z: 0.08 },
  };
  const DATA = [0.122, 0.373, 0.659], DATA_DISTAL = [0.29, 0.56, 0.85], GREY = [0.8, 0.82, 0.85], JOINT = [0.106, 0.141, 0.188];
  const ROOT = [0, 0, 0.95]; // the pelvis (hip centre height)

  function create(canvas) {
    const gl = canvas.getContext("webgl", { antialias: true, preserveDrawingBuffer: true });
    if (!gl) return null;
    const compile = (type, src) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    };
    const prog = gl.createProgram();
    gl.attachShader(prog, compile(gl.VERTEX_SHADER, VS));
    gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    const loc = (n) => gl.getUniformLocation(prog, n);
    const u = { mvp: loc("uMvp"), model: loc("uModel"), nrm: loc("uNrm"), color: loc("uColor"), lit: loc("uLit"), light: loc("uLight") };
    const a = { pos: gl.getAttribLocation(prog, "aPos"), nrm: gl.getAttribLocation(prog, "aNrm"), front: gl.getAttribLocation(prog, "aFront") };
    const mesh = (data) => { const b = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, b); gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW); return { b, n: data.length / 7 }; };
    const meshes = { cube: mesh(cube()), sphere: mesh(sphere()), grid: mesh(grid()) };

    // yaw 0: the camera in front of the patient; null: chosen from the data at the next drawing
    // (in front and to the side with sensors, close up on the arms if there is no leg data).
    const view = { yaw: null, pitch: 0.18, dist: null, facing: null, target: [0, 0, 0.9] };
    const out = { mode: "webgl", frames: 0, drawn: {}, joints: {}, view };

    function use(m) {
      gl.bindBuffer(gl.ARRAY_BUFFER, m.b);
      gl.enableVertexAttribArray(a.pos); gl.vertexAttribPointer(a.pos, 3, gl.FLOAT, false, 28, 0);
      gl.enableVertexAttribArray(a.nrm); gl.vertexAttribPointer(a.nrm, 3, gl.FLOAT, false, 28, 12);
      gl.enableVertexAttribArray(a.front); gl.vertexAttribPointer(a.front, 1, gl.FLOAT, false, 28, 24);
    }
    function draw(m, model, nrm, color, mode = gl.TRIANGLES, lit = 1) {
      use(m);
      gl.uniformMatrix4fv(u.model, false, model);
      gl.uniformMatrix3fv(u.nrm, false, nrm);
      gl.uniform3fv(u.color, color);
      gl.uniform1f(u.lit, lit);
      gl.drawArrays(mode, 0, m.n);
    }
    function box(R, size, centre, color) { const [m, n] = boxMatrices(R, size, centre); draw(meshes.cube, m, n, color); }
    function ball(p, d, color) { const I = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]; const [m, n] = boxMatrices(I, [d, d, d], p); draw(meshes.sphere, m, n, color); }

    // Where the patient faces, fixed until the view is reset: up x the right (Z) axis of a
    // segment with data, made horizontal. In the calibration pose every segment frame is the
    // body frame, and flexion (the usual exercise) turns a segment about its Z axis, so Z keeps
    // pointing to the patient's right while the arm moves.
    function facing(segs) {
      for (const name of ["thorax", "pelvis", "right_upper_arm", "left_upper_arm", "right_thigh", "left_thigh", "right_forearm", "left_forearm"]) {
        if (!segs[name]) continue;
        const z = apply(quatMatrix(segs[name]), [0, 0, 1]);
        if (Math.hypot(z[0], z[1]) > 0.3) return norm(cross([0, 0, 1], [z[0], z[1], 0]));
      }
      return null;
    }

    function render(bed, size) {
      const segs = (bed && bed.segments) || {};
      if (!view.facing) view.facing = facing(segs);
      const names = Object.keys(segs);
      const legs = names.some((n) => /thigh|shank|foot|pelvis/.test(n));
      if (view.yaw === null) {
        const right = names.some((n) => n.startsWith("right_")), left = names.some((n) => n.startsWith("left_"));
        view.yaw = right && !left ? -0.6 : left && !right ? 0.6 : 0;
      } else if (typeof view.yaw === "string") { // "side": the side with sensors
        view.yaw = names.some((n) => n.startsWith("right_")) ? -Math.PI / 2 : Math.PI / 2;
      }
      if (view.dist === null) {
        view.dist = legs ? 3.0 : 1.9;
        view.target = legs ? [0, 0, 0.9] : [0, 0, 1.2];
      }
      const f = view.facing || [0, 1, 0];
      const up = [0, 0, 1], right = cross(f, up);
      const B = [[f[0], up[0], right[0]], [f[1], up[1], right[1]], [f[2], up[2], right[2]]]; // body frame
      const [w, h] = size;
      const dpr = window.devicePixelRatio || 1;
      const pw = Math.max(1, Math.round(w * dpr)), ph = Math.max(1, Math.round(h * dpr));
      if (canvas.width !== pw || canvas.height !== ph) { canvas.width = pw; canvas.height = ph; }
      gl.viewport(0, 0, pw, ph);
      gl.clearColor(0.984, 0.988, 0.992, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      gl.useProgram(prog);
      // The camera orbits the patient's middle; yaw 0 looks at the patient from the front.
      const target = view.target;
      const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw);
      const dir = [f[0] * cy - f[1] * sy, f[0] * sy + f[1] * cy, 0];
      const eye = add(target, [dir[0] * view.dist * Math.cos(view.pitch), dir[1] * view.dist * Math.cos(view.pitch), view.dist * Math.sin(view.pitch)]);
      gl.uniformMatrix4fv(u.mvp, false, mul(perspective(0.7, pw / ph, 0.05, 50), lookAt(eye, target, up)));
      // A light over the viewer's shoulder: the faces turned to the camera are lit.
      const toEye = norm(add(eye, scale(target, -1)));
      gl.uniform3fv(u.light, norm(add(add(toEye, [0, 0, 0.9]), scale(cross(toEye, up), -0.5))));
      const I4 = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]);
      draw(meshes.grid, I4, new Float32Array([1, 0, 0, 0, 1, 0, 0, 0, 1]), [0.8, 0.83, 0.86], gl.LINES, 0);

      const drawn = {}, joints = {};
      const R = (name) => (segs[name] ? quatMatrix(segs[name]) : B);
      const colour = (name, distal) => (segs[name] ? (distal ? DATA_DISTAL : DATA) : GREY);
      // Trunk: pelvis at the root, thorax above it, the head on top.
      const Rp = R("pelvis"), Rt = R("thorax");
      box(Rp, [0.18, 0.16, 0.30], add(ROOT, apply(Rp, [0, 0.03, 0])), colour("pelvis"));
      const neckBase = add(ROOT, apply(Rp, [0, 0.11, 0]));
      box(Rt, [0.20, 0.44, 0.34], add(neckBase, apply(Rt, [0, 0.22, 0])), colour("thorax"));
      ball(add(neckBase, apply(R("head"), [0, 0.58, 0])), 0.2, colour("head"));
      for (const name of ["pelvis", "thorax", "head"]) if (segs[name]) drawn[name] = segs[name];
      for (const side of ["right", "left"]) {
        const s = side === "right" ? 1 : -1;
        const chains = [
          [add(neckBase, apply(Rt, [0, 0.42, 0.2 * s])), ["upper_arm", "forearm", "hand"]],
          [add(ROOT, apply(Rp, [0, -0.05, 0.1 * s])), ["thigh", "shank", "foot"]],
        ];
        for (const [root, chain] of chains) {
          let p = root;
          chain.forEach((seg, k) => {
            const name = `${side}_${seg}`, g = LIMB[seg], Rs = R(name);
            const d = apply(Rs, g.dir);
            const sizeLocal = g.dir[0] ? [g.len, g.y, g.z] : [g.x, g.len, g.z];
            box(Rs, sizeLocal, add(p, scale(d, g.len / 2)), colour(name, k > 0));
            ball(p, Math.max(g.x || g.y, g.z) * 1.15, JOINT);
            joints[name] = [p, add(p, scale(d, g.len))].map((v) => v.map((c) => Math.round(c * 1e4) / 1e4));
            if (segs[name]) drawn[name] = segs[name];
            p = add(p, scale(d, g.len));
          });
        }
      }
      out.frames += 1;
      out.drawn = drawn;
      out.joints = joints;
    }

    // Orbit by drag (mouse, pen or one finger), zoom by wheel or two fingers.
    const pointers = new Map();
    let pinch = null;
    canvas.addEventListener("pointerdown", (e) => { canvas.setPointerCapture(e.pointerId); pointers.set(e.pointerId, [e.clientX, e.clientY]); });
    canvas.addEventListener("pointermove", (e) => {
      const prev = pointers.get(e.pointerId);
      if (!prev) return;
      pointers.set(e.pointerId, [e.clientX, e.clientY]);
      if (pointers.size === 2) {
        const [p1, p2] = [...pointers.values()];
        const d = Math.hypot(p1[0] - p2[0], p1[1] - p2[1]);
        if (pinch) view.dist = Math.min(8, Math.max(1.2, view.dist * pinch / d));
        pinch = d;
      } else {
        view.yaw -= (e.clientX - prev[0]) / 120;
        view.pitch = Math.min(1.4, Math.max(-0.6, view.pitch + (e.clientY - prev[1]) / 160));
      }
      out.onchange && out.onchange();
    });
    const release = (e) => { pointers.delete(e.pointerId); pinch = null; };
    canvas.addEventListener("pointerup", release);
    canvas.addEventListener("pointercancel", release);
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      view.dist = Math.min(8, Math.max(1.2, view.dist * Math.exp(e.deltaY / 600)));
      out.onchange && out.onchange();
    }, { passive: false });

    out.render = render;
    out.reset = (yaw = null) => { view.yaw = yaw; view.pitch = 0.18; view.dist = null; view.facing = null; out.onchange && out.onchange(); };
    return out;
  }

  return { create, quatMatrix };
})();
