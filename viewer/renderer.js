// WebGL2 renderer: per-block ray-march passes blended front to back into float targets, then one
// deferred-MLP pass. See citymath/baked_render.py for the rules implemented by the shaders.

import { FULLSCREEN_VS, blockFragmentShader, finalFragmentShader, BLIT_FS } from './shaders.js';

const OCC_ORDER = [128, 64, 32, 16, 8, 4];  // coarse first (the shader stops at the first empty cell)
const MAX_OCC = 5;  // occupancy textures the shader samples (uOcc[5])
const T_FAR = 1e7;
const BIG = 1e30;

function compile(gl, type, src, name) {
  const s = gl.createShader(type);
  gl.shaderSource(s, src);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) {
    const log = gl.getShaderInfoLog(s);
    gl.deleteShader(s);
    throw new Error(`${name}: shader compile failed: ${log}`);
  }
  return s;
}

function colorAttachments(gl) {
  return [gl.COLOR_ATTACHMENT0, gl.COLOR_ATTACHMENT1, gl.COLOR_ATTACHMENT2, gl.COLOR_ATTACHMENT3];
}

function program(gl, vs, fs, name) {
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, vs, name + ' (vertex)'));
  gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, fs, name + ' (fragment)'));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`${name}: link failed: ${gl.getProgramInfoLog(p)}`);
  const uniforms = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; i++) {
    const info = gl.getActiveUniform(p, i);
    const base = info.name.replace(/\[0\]$/, '');
    uniforms[base] = gl.getUniformLocation(p, info.name);
    if (info.size > 1) {
      for (let k = 0; k < info.size; k++) uniforms[`${base}[${k}]`] = gl.getUniformLocation(p, `${base}[${k}]`);
    }
  }
  return { p, u: uniforms };
}

export class Renderer {
  constructor(canvas, { exactFilter = false, mlpDims = null } = {}) {
    const gl = canvas.getContext('webgl2', {
      antialias: false, depth: false, stencil: false, alpha: false,
      preserveDrawingBuffer: true, premultipliedAlpha: false, powerPreference: 'high-performance',
    });
    if (!gl) throw new Error('WebGL2 is not available');
    this.gl = gl;
    this.canvas = canvas;
    this.extColorFloat = gl.getExtension('EXT_color_buffer_float');
    this.extFloatBlend = gl.getExtension('EXT_float_blend');
    this.extHalf = this.extColorFloat ? null : gl.getExtension('EXT_color_buffer_half_float');
    this.extIndexed = gl.getExtension('OES_draw_buffers_indexed');
    if (!this.extColorFloat && !this.extHalf) throw new Error('float render targets (EXT_color_buffer_float) are not available');
    // RGBA32F blends only with EXT_float_blend; RGBA16F blends with EXT_color_buffer_float alone
    this.accumFormat = this.extColorFloat && this.extFloatBlend ? 'RGBA32F' : 'RGBA16F';
    gl.getExtension('OES_texture_float_linear');
    this.exactFilter = exactFilter;
    this.vao = gl.createVertexArray();
    this.blockProg = program(gl, FULLSCREEN_VS, blockFragmentShader({ exactFilter }), 'block pass');
    this.blitProg = program(gl, FULLSCREEN_VS, BLIT_FS, 'blit');
    this.mlpTex = null;
    this.finalProg = null;
    this.setMLPDims(mlpDims);
    this.mlpKey = null;
    this.mlpBytes = 0;
    this.targets = null;
    this.dummy = this._dummyTextures();
  }

  /** (Re)build the final pass for MLP layer sizes [34, ..., 3] (null: no MLP). */
  setMLPDims(dims) {
    const same = JSON.stringify(dims || null) === JSON.stringify(this.mlpDims || null);
    if (same && this.finalProg) return;
    if (dims && (dims[0] !== 34 || dims[dims.length - 1] !== 3)) {
      throw new Error(`deferred MLP: expected 34 inputs and 3 outputs, got ${dims[0]} -> ${dims[dims.length - 1]}`);
    }
    const gl = this.gl;
    if (this.finalProg) gl.deleteProgram(this.finalProg.p);
    this.mlpDims = dims;
    this.finalProg = program(gl, FULLSCREEN_VS, finalFragmentShader(dims), 'final pass');
    this.mlpKey = null;
  }

  /**
   * Upload the MLPs of a frame: `layersList` = one layer list per MLP index (shared: one; per
   * block: one per draw, in draw order). Layers {W: in x out rows, b: out}, MERF's layout.
   * `key` identifies the list (no re-upload while it stays the same).
   */
  setMLPs(layersList, key) {
    if (key !== undefined && key === this.mlpKey) return;
    const gl = this.gl, dims = this.mlpDims;
    if (!dims) return;
    const o4max = Math.max(...dims.slice(1).map((n) => Math.ceil(n / 4)));
    const rows = dims.slice(0, -1).reduce((a, n) => a + n + 1, 0);
    const n = Math.max(1, layersList.length);
    const data = new Float32Array(o4max * 4 * rows * n);
    layersList.forEach((layers, m) => {
      if (!layers) return;
      if (layers.length !== dims.length - 1) throw new Error(`deferred MLP ${m}: ${layers.length} layers, expected ${dims.length - 1}`);
      let off = m * rows;
      layers.forEach((l, li) => {
        const nin = dims[li], nout = dims[li + 1];
        if (l.W.length !== nin || l.b.length !== nout || l.W.some((r) => r.length !== nout)) {
          throw new Error(`deferred MLP ${m} layer ${li}: expected ${nin}x${nout} weights and ${nout} biases`);
        }
        for (let r = 0; r <= nin; r++) {
          const row = r < nin ? l.W[r] : l.b;
          for (let o = 0; o < nout; o++) data[(off + r) * o4max * 4 + o] = row[o];
        }
        off += nin + 1;
      });
    });
    if (this.mlpTex) gl.deleteTexture(this.mlpTex);
    this.mlpTex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.mlpTex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, o4max, rows * n, 0, gl.RGBA, gl.FLOAT, data);
    this._nearest(gl.TEXTURE_2D);
    this.mlpRows = rows;
    this.mlpBytes = data.byteLength;
    this.mlpKey = key;
  }

  _nearest(target) {
    const gl = this.gl;
    gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texParameteri(target, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(target, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    if (target !== gl.TEXTURE_2D) gl.texParameteri(target, gl.TEXTURE_WRAP_R, gl.CLAMP_TO_EDGE);
  }

  _linear(target) {
    const gl = this.gl;
    gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(target, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(target, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    if (target !== gl.TEXTURE_2D) gl.texParameteri(target, gl.TEXTURE_WRAP_R, gl.CLAMP_TO_EDGE);
  }

  _tex3D(internal, format, type, w, h, d, data, linear) {
    const gl = this.gl;
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_3D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage3D(gl.TEXTURE_3D, 0, internal, w, h, d, 0, format, type, data);
    linear ? this._linear(gl.TEXTURE_3D) : this._nearest(gl.TEXTURE_3D);
    return t;
  }

  _texArray(w, h, layers, data) {
    const gl = this.gl;
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA8, w, h, layers, 0, gl.RGBA, gl.UNSIGNED_BYTE, data);
    this.exactFilter ? this._nearest(gl.TEXTURE_2D_ARRAY) : this._linear(gl.TEXTURE_2D_ARRAY);
    return t;
  }

  _tex2D(w, h, data) {  // RGBA8, read with texelFetch (exact bilinear in the shader)
    const gl = this.gl;
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, w, h, 0, gl.RGBA, gl.UNSIGNED_BYTE, data);
    this._nearest(gl.TEXTURE_2D);
    return t;
  }

  _dummyTextures() {
    const gl = this.gl;
    const z4 = new Uint8Array(4);
    const planes = this._texArray(1, 1, 1, z4);
    const atlas = this._tex3D(gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, 1, 1, 1, z4, true);
    const index = this._tex3D(gl.RGB8UI, gl.RGB_INTEGER, gl.UNSIGNED_BYTE, 1, 1, 1, new Uint8Array([255, 255, 255]), false);
    const occ = this._tex3D(gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, 1, 1, 1, new Uint8Array([1]), false);
    const tex2d = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex2d);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, 1, 1, 0, gl.RGBA, gl.FLOAT, new Float32Array(4));
    this._nearest(gl.TEXTURE_2D);
    const floor = this._tex2D(1, 1, z4);
    return { planes, atlas, index, occ, tex2d, floor };
  }

  /**
   * Upload one decoded block (see blocks.js `decodeBlock`) and return its GPU record with the
   * exact number of texture bytes allocated (`bytes`).
   */
  uploadBlock(dec) {
    const gl = this.gl;
    const g = { params: dec.params, textures: [], bytes: 0 };
    const p = dec.params;
    if (p.T > 0) {
      g.planeRGBD = this._texArray(p.T, p.T, 3, dec.planeRGBD);
      g.planeFeat = this._texArray(p.T, p.T, 3, dec.planeFeat);
      g.textures.push(g.planeRGBD, g.planeFeat);
      g.bytes += 2 * 3 * p.T * p.T * 4;
    }
    if (p.S > 0) {
      const [W, H, D] = p.atlas;
      const lin = !this.exactFilter;
      g.atlasRGBD = this._tex3D(gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, W, H, D, dec.atlasRGBD, lin);
      g.atlasFeat = this._tex3D(gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, W, H, D, dec.atlasFeat, lin);
      const N = p.N;
      g.index = this._tex3D(gl.RGB8UI, gl.RGB_INTEGER, gl.UNSIGNED_BYTE, N, N, N, dec.index, false);
      g.textures.push(g.atlasRGBD, g.atlasFeat, g.index);
      g.bytes += 2 * W * H * D * 4 + N * N * N * 3;
    }
    if (dec.floorRGB) {
      const [fw, fh] = dec.floorSize;
      g.floorRGB = this._tex2D(fw, fh, dec.floorRGB);
      g.floorFeat = this._tex2D(fw, fh, dec.floorFeat);
      g.textures.push(g.floorRGB, g.floorFeat);
      g.bytes += 2 * fw * fh * 4;
    }
    g.occ = [];
    const finest = Math.min(...Object.keys(dec.occupancy).map(Number));
    // combined grids (blocks.js combineOccupancy): the finest decides; coarser ones only speed up
    // jumps, so those of 2^3 cells or fewer (nearly always occupied) are not even sampled, and of
    // the rest the shader takes the MAX_OCC finest
    const used = OCC_ORDER.filter((f) => dec.occupancy[f] && (f === finest || dec.occupancy[f].v > 2))
      .slice(-MAX_OCC);
    for (const f of used) {
      const o = dec.occupancy[f];
      const t = this._tex3D(gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, o.v, o.v, o.v, o.data, false);
      g.occ.push({ f, v: o.v, tex: t });
      g.textures.push(t);
      g.bytes += o.v * o.v * o.v;
    }
    return g;
  }

  freeBlock(g) {
    for (const t of g.textures) this.gl.deleteTexture(t);
    g.textures = [];
  }

  _ensureTargets(w, h) {
    const gl = this.gl;
    if (this.targets && this.targets.w === w && this.targets.h === h) return this.targets;
    if (this.targets) {
      const o = this.targets;
      for (const t of [...o.accum, o.final, o.domPrev, o.avg]) if (t) gl.deleteTexture(t);
      for (const f of [o.fbAccum, o.fbFinal, o.fbDomPrev, o.fbAvg]) if (f) gl.deleteFramebuffer(f);
    }
    const fmt = this.accumFormat === 'RGBA32F' ? gl.RGBA32F : gl.RGBA16F;
    const mk = (internal) => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texStorage2D(gl.TEXTURE_2D, 1, internal, w, h);
      this._nearest(gl.TEXTURE_2D);
      return t;
    };
    const domFmt = this.extColorFloat ? gl.RGBA32F : gl.RGBA16F;
    const accum = [mk(fmt), mk(fmt), mk(fmt), mk(domFmt)];
    const fbAccum = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbAccum);
    accum.forEach((t, i) => gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0 + i, gl.TEXTURE_2D, t, 0));
    gl.drawBuffers([gl.COLOR_ATTACHMENT0, gl.COLOR_ATTACHMENT1, gl.COLOR_ATTACHMENT2, gl.COLOR_ATTACHMENT3]);
    let st = gl.checkFramebufferStatus(gl.FRAMEBUFFER);
    if (st !== gl.FRAMEBUFFER_COMPLETE) throw new Error(`accumulation framebuffer incomplete (0x${st.toString(16)}, ${this.accumFormat})`);
    const final = mk(this.extColorFloat ? gl.RGBA32F : gl.RGBA16F);
    const fbFinal = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbFinal);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, final, 0);
    st = gl.checkFramebufferStatus(gl.FRAMEBUFFER);
    if (st !== gl.FRAMEBUFFER_COMPLETE) throw new Error(`final framebuffer incomplete (0x${st.toString(16)})`);
    const domPrev = mk(domFmt);
    const fbDomPrev = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbDomPrev);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, domPrev, 0);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.targets = { w, h, accum, fbAccum, final, fbFinal, domPrev, fbDomPrev };
    return this.targets;
  }

  _cameraUniforms(u, cam, jitter) {
    const gl = this.gl;
    const { pose, K } = cam;
    gl.uniform2f(u.uSize, K.width, K.height);
    gl.uniform4f(u.uK, K.fx, K.fy, K.cx, K.cy);
    gl.uniform2f(u.uJitter, jitter[0], jitter[1]);
    // column-major mat3 of the rotation (columns right, down, forward)
    gl.uniformMatrix3fv(u.uR, false, new Float32Array([
      pose[0][0], pose[1][0], pose[2][0], pose[0][1], pose[1][1], pose[2][1], pose[0][2], pose[1][2], pose[2][2]]));
  }

  /**
   * Render one frame. `draws`: front-to-back list of {gpu, center, scale, clip: [x0,x1,y0,y1]
   * world (+-Infinity), tint: [r,g,b,strength]}; `opts`: {settings (manifest render block),
   * mlpMode: 'shared'|'per_block'|'none', jitter: [dx, dy], showAlpha, toCanvas}. Leaves the
   * final float image in the final target.
   */
  render(cam, draws, opts) {
    const { width: w, height: h } = cam.K;
    if (this.canvas.width !== w || this.canvas.height !== h) { this.canvas.width = w; this.canvas.height = h; }
    const tg = this._ensureTargets(w, h);
    const st = opts.settings;
    const jitter = opts.jitter || [0, 0];
    const perBlock = opts.mlpMode === 'per_block' && !!this.mlpDims;
    const indexed = this._beginBlockPass(tg, w, h, perBlock);
    this._blockPassUniforms(cam, st, opts, jitter, perBlock, tg);
    draws.forEach((dr, k) => this._drawBlock(dr, k, cam, st, tg, perBlock, indexed));
    this._endBlockPass(indexed);
    this._finalPass(cam, tg, st, opts, jitter, perBlock);
    if (opts.toCanvas !== false) this.present();
  }

  /** Clear the accumulation targets and set up front-to-back blending; returns whether the
   * dominance attachment is excluded from blending per attachment (OES_draw_buffers_indexed). */
  _beginBlockPass(tg, w, h, perBlock) {
    const gl = this.gl;
    const C = colorAttachments(gl);
    gl.bindVertexArray(this.vao);
    gl.viewport(0, 0, w, h);
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);
    gl.disable(gl.SCISSOR_TEST);
    gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbAccum);
    gl.drawBuffers(C);
    for (let i = 0; i < 3; i++) gl.clearBufferfv(gl.COLOR, i, [0, 0, 0, 0]);
    // dominance: best weight 0 with draw 0 (the reference's first block in order), A = 0
    gl.clearBufferfv(gl.COLOR, 3, [0, 0, 0, 0]);
    if (perBlock) {
      gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbDomPrev);
      gl.clearBufferfv(gl.COLOR, 0, [0, 0, 0, 0]);
      gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbAccum);
    }
    // front-to-back "under" blending: dst += (1 - dst.a) * src, alpha included
    gl.enable(gl.BLEND);
    gl.blendEquation(gl.FUNC_ADD);
    gl.blendFunc(gl.ONE_MINUS_DST_ALPHA, gl.ONE);
    const indexed = perBlock && this.extIndexed;
    if (indexed) this.extIndexed.disableiOES(gl.BLEND, 3);
    gl.drawBuffers(perBlock && indexed ? C : [C[0], C[1], C[2], gl.NONE]);
    return indexed;
  }

  /** The block program and the uniforms every block of the frame shares. */
  _blockPassUniforms(cam, st, opts, jitter, perBlock, tg) {
    const gl = this.gl;
    const bp = this.blockProg, u = bp.u;
    gl.useProgram(bp.p);
    this._cameraUniforms(u, cam, jitter);
    gl.uniform1f(u.uNear, st.near);
    gl.uniform1f(u.uTFar, st.t_far_local ?? T_FAR);
    gl.uniform1f(u.uAlphaSkip, st.alpha_skip ?? 0.5 / 255);
    gl.uniform1f(u.uVisStop, st.vis_stop ?? 1 / 255);
    const dc = st.density_clamp;
    gl.uniform2f(u.uDensityClamp, dc ? dc[0] : -BIG, dc ? dc[1] : BIG);
    gl.uniform1i(u.uMaxSamples, opts.maxSamples ?? 1 << 20);
    gl.uniform1i(u.uDominance, perBlock ? 1 : 0);
    const units = { uPlaneRGBD: 0, uPlaneFeat: 1, uAtlasRGBD: 2, uAtlasFeat: 3, uIndex: 4, uDomPrev: 10,
      uFloorRGB: 11, uFloorFeat: 12 };
    for (const [k, v] of Object.entries(units)) gl.uniform1i(u[k], v);
    for (let l = 0; l < 5; l++) gl.uniform1i(u[`uOcc[${l}]`], 5 + l);
    this._bind(10, gl.TEXTURE_2D, perBlock ? tg.domPrev : this.dummy.tex2d);
  }

  _bind(unit, target, tex) {
    const gl = this.gl;
    gl.activeTexture(gl.TEXTURE0 + unit);
    gl.bindTexture(target, tex);
  }

  /** Ray-march draw `k` (block `dr`) into the accumulation targets: its frame, textures, draw. */
  _drawBlock(dr, k, cam, st, tg, perBlock, indexed) {
    const gl = this.gl;
    const C = colorAttachments(gl);
    const u = this.blockProg.u;
    const c = cam.center;
    const g = dr.gpu, p = g.params, s = dr.scale;
    const { width: w, height: h } = cam.K;
    gl.uniform3f(u.uOrigin, (c[0] - dr.center[0]) * s, (c[1] - dr.center[1]) * s, (c[2] - dr.center[2]) * s);
    gl.uniform1f(u.uScale, s);
    const lb = (v, i) => (Number.isFinite(v) ? (v - dr.center[i]) * s : (v < 0 ? -BIG : BIG));
    gl.uniform4f(u.uBox, lb(dr.clip[0], 0), lb(dr.clip[1], 0), lb(dr.clip[2], 1), lb(dr.clip[3], 1));
    const fl = dr.floor && g.floorRGB ? dr.floor : null;  // rule 7b
    gl.uniform1i(u.uHasFloor, fl ? 1 : 0);
    if (fl) {
      gl.uniform1f(u.uFloorZ, (fl.z - dr.center[2]) * s);
      gl.uniform4f(u.uFloorRect, lb(fl.rect[0], 0), lb(fl.rect[1], 0), lb(fl.rect[2], 1), lb(fl.rect[3], 1));
    }
    this._bind(11, gl.TEXTURE_2D, fl ? g.floorRGB : this.dummy.floor);
    this._bind(12, gl.TEXTURE_2D, fl ? g.floorFeat : this.dummy.floor);
    const R = p.T > 0 ? p.T : p.S;
    gl.uniform1f(u.uVoxel, 4 / R);
    gl.uniform1f(u.uStep, 4 / R / (st.step_mult || 1));
    gl.uniform1i(u.uHasPlanes, p.T > 0 ? 1 : 0);
    gl.uniform1i(u.uHasGrid, p.S > 0 ? 1 : 0);
    gl.uniform1f(u.uTriRes, p.T);
    gl.uniform1f(u.uSparseVoxel, p.S > 0 ? 4 / p.S : 1);
    gl.uniform1f(u.uBlockSize, p.B);
    gl.uniform1f(u.uIndexRes, p.N || 1);
    if (p.S > 0) gl.uniform3f(u.uAtlasSize, p.atlas[0], p.atlas[1], p.atlas[2]);
    gl.uniform2f(u.uRangeDensity, p.rangeDensity[0], p.rangeDensity[1]);
    gl.uniform2f(u.uRangeFeatures, p.rangeFeatures[0], p.rangeFeatures[1]);
    gl.uniform1f(u.uDrawIndex, k);
    const tint = dr.tint || [0, 0, 0, 0];
    gl.uniform4f(u.uTint, tint[0], tint[1], tint[2], tint[3]);
    this._bind(0, gl.TEXTURE_2D_ARRAY, g.planeRGBD || this.dummy.planes);
    this._bind(1, gl.TEXTURE_2D_ARRAY, g.planeFeat || this.dummy.planes);
    this._bind(2, gl.TEXTURE_3D, g.atlasRGBD || this.dummy.atlas);
    this._bind(3, gl.TEXTURE_3D, g.atlasFeat || this.dummy.atlas);
    this._bind(4, gl.TEXTURE_3D, g.index || this.dummy.index);
    const occSize = [], occCell = [];
    for (let l = 0; l < 5; l++) {
      const o = g.occ[l];
      this._bind(5 + l, gl.TEXTURE_3D, o ? o.tex : this.dummy.occ);
      occSize.push(o ? o.v : 1, o ? o.v : 1, o ? o.v : 1);
      occCell.push(o ? (4 / R) * o.f : 4);
    }
    gl.uniform3iv(u.uOccSize, new Int32Array(occSize));
    gl.uniform1fv(u.uOccCell, new Float32Array(occCell));
    gl.uniform1i(u.uNumOcc, g.occ.length);
    if (perBlock && k > 0) {
      // the dominance update reads the state before this block: copy attachment 3
      gl.bindFramebuffer(gl.READ_FRAMEBUFFER, tg.fbAccum);
      gl.readBuffer(gl.COLOR_ATTACHMENT3);
      gl.bindFramebuffer(gl.DRAW_FRAMEBUFFER, tg.fbDomPrev);
      gl.blitFramebuffer(0, 0, w, h, 0, 0, w, h, gl.COLOR_BUFFER_BIT, gl.NEAREST);
      gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbAccum);
      gl.readBuffer(gl.COLOR_ATTACHMENT0);
    }
    if (perBlock && !indexed) {
      // no per-attachment blend state: draw the blended targets, then the dominance alone
      gl.drawBuffers([C[0], C[1], C[2], gl.NONE]);
      gl.enable(gl.BLEND);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
      gl.drawBuffers([gl.NONE, gl.NONE, gl.NONE, C[3]]);
      gl.disable(gl.BLEND);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
      gl.enable(gl.BLEND);
    } else {
      gl.drawArrays(gl.TRIANGLES, 0, 3);
    }
  }

  _endBlockPass(indexed) {
    const gl = this.gl;
    gl.disable(gl.BLEND);
    if (indexed) this.extIndexed.enableiOES(gl.BLEND, 3);
    gl.disable(gl.BLEND);
  }

  /** The deferred-MLP pass from the accumulation targets into the float target. */
  _finalPass(cam, tg, st, opts, jitter, perBlock) {
    const gl = this.gl;
    const fp = this.finalProg, fu = fp.u;
    gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbFinal);
    gl.drawBuffers([gl.COLOR_ATTACHMENT0]);
    gl.useProgram(fp.p);
    this._cameraUniforms(fu, cam, jitter);
    const bg = st.background || [1, 1, 1];
    gl.uniform3f(fu.uBackground, bg[0], bg[1], bg[2]);
    gl.uniform1f(fu.uInputZero, st.mlp_input_zero ?? 0.1 / 255);
    gl.uniform1i(fu.uShowAlpha, opts.showAlpha ? 1 : 0);
    gl.uniform1i(fu.uPerBlock, perBlock ? 1 : 0);
    gl.uniform1i(fu.uHasMLP, this.mlpDims && this.mlpTex && opts.mlpMode !== 'none' ? 1 : 0);
    gl.uniform1i(fu.uRowsPerMLP, this.mlpRows || 0);
    for (let i = 0; i < 4; i++) {
      gl.activeTexture(gl.TEXTURE0 + i);
      gl.bindTexture(gl.TEXTURE_2D, tg.accum[i]);
    }
    gl.uniform1i(fu.uAccum0, 0);
    gl.uniform1i(fu.uAccum1, 1);
    gl.uniform1i(fu.uAccum2, 2);
    gl.uniform1i(fu.uDom, 3);
    gl.activeTexture(gl.TEXTURE4);
    gl.bindTexture(gl.TEXTURE_2D, this.mlpTex || this.dummy.tex2d);
    gl.uniform1i(fu.uW, 4);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }

  /** Copy the final float image to the canvas (8-bit, clamped). */
  present() {
    const gl = this.gl, tg = this.targets;
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.viewport(0, 0, tg.w, tg.h);
    gl.useProgram(this.blitProg.p);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, tg.final);
    gl.uniform1i(this.blitProg.u.uTex, 0);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }

  /**
   * Progressive refinement: average the final image of frame n (0 = first) into the running
   * mean (weight 1 / (n + 1)). Not used with ?deterministic=1.
   */
  accumulate(n) {
    const gl = this.gl, tg = this.targets;
    if (!tg.avg || tg.avgW !== tg.w || tg.avgH !== tg.h) {
      if (tg.avg) { gl.deleteTexture(tg.avg); gl.deleteFramebuffer(tg.fbAvg); }
      tg.avg = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, tg.avg);
      gl.texStorage2D(gl.TEXTURE_2D, 1, this.accumFormat === 'RGBA32F' ? gl.RGBA32F : gl.RGBA16F, tg.w, tg.h);
      this._nearest(gl.TEXTURE_2D);
      tg.fbAvg = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbAvg);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tg.avg, 0);
      tg.avgW = tg.w; tg.avgH = tg.h;
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbAvg);
    gl.viewport(0, 0, tg.w, tg.h);
    gl.useProgram(this.blitProg.p);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, tg.final);
    gl.uniform1i(this.blitProg.u.uTex, 0);
    if (n > 0) {
      gl.enable(gl.BLEND);
      gl.blendColor(0, 0, 0, 1 / (n + 1));
      gl.blendFunc(gl.CONSTANT_ALPHA, gl.ONE_MINUS_CONSTANT_ALPHA);
    }
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.disable(gl.BLEND);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /** Show the running average on the canvas. */
  presentAverage() {
    const gl = this.gl, tg = this.targets;
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.viewport(0, 0, tg.w, tg.h);
    gl.useProgram(this.blitProg.p);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, tg.avg);
    gl.uniform1i(this.blitProg.u.uTex, 0);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }

  /** Read one pixel of the canvas: forces the GPU to finish the frame (for timing). */
  readPixel() {
    const gl = this.gl;
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const px = new Uint8Array(4);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
    return px;
  }

  /** Final image as Float32Array RGBA, rows top to bottom (unclipped). */
  readFinal() {
    const gl = this.gl, tg = this.targets;
    gl.bindFramebuffer(gl.FRAMEBUFFER, tg.fbFinal);
    const buf = new Float32Array(tg.w * tg.h * 4);
    gl.readPixels(0, 0, tg.w, tg.h, gl.RGBA, gl.FLOAT, buf);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const out = new Float32Array(buf.length), row = tg.w * 4;
    for (let y = 0; y < tg.h; y++) out.set(buf.subarray((tg.h - 1 - y) * row, (tg.h - y) * row), y * row);
    return out;
  }

  /** Block accumulation targets as Float32Array RGBA (k = 0: C, A; 1: F.xyz; 2: F.w), top row first. */
  readAccum(k) {
    const gl = this.gl, tg = this.targets;
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, tg.fbAccum);
    gl.readBuffer(gl.COLOR_ATTACHMENT0 + k);
    const buf = new Float32Array(tg.w * tg.h * 4);
    gl.readPixels(0, 0, tg.w, tg.h, gl.RGBA, gl.FLOAT, buf);
    gl.readBuffer(gl.COLOR_ATTACHMENT0);
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
    const out = new Float32Array(buf.length), row = tg.w * 4;
    for (let y = 0; y < tg.h; y++) out.set(buf.subarray((tg.h - 1 - y) * row, (tg.h - y) * row), y * row);
    return out;
  }

  finish() { this.gl.finish(); }
}
