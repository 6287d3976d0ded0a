// cityweb viewer: reads the scene manifest, picks levels of detail, streams blocks within a GPU
// memory budget and renders them with the block pass + deferred MLP (renderer.js).
//
// Query parameters:
//   manifest=URL        scene manifest (default /scene/manifest.json)
//   budget_mb=N         GPU texture budget for blocks (default 512)
//   deterministic=1     no jitter, no progressive accumulation (renders are exact repeats)
//   static=1            no animation loop: frames only through window.cityweb.renderOnce()
//   exact_filter=1      exact (texelFetch) trilinear/bilinear filtering instead of the hardware's
//   levels=1            start with level colouring on
//   max_level=N         never use blocks finer than... (debug) / min_level=N never coarser
//   scale=F             internal resolution relative to the canvas' CSS size (default 1)
//   fly=1               start in fly mode
//   timer_query=0       time frames by readback even where the browser has a GPU timer query

import { Renderer } from './renderer.js';
import { BlockCache, decodeBlock, gpuBytes } from './blocks.js';
import { normalizeManifest, selectCut, buildDraws, blockDistance } from './scene.js';
import { checkIntrinsics, frustumPlanes, intrinsicsFromFov, lookAt, poseAxis, poseCenter, toPose, add, scale } from './camera.js';
import { Controls } from './controls.js';
import { FrameTimer } from './frametime.js';

const LEVEL_TINTS = [[1.0, 0.25, 0.2], [0.2, 0.8, 0.25], [0.25, 0.45, 1.0], [1.0, 0.85, 0.1], [0.85, 0.3, 1.0], [0.1, 0.9, 0.9]];
const HALTON = Array.from({ length: 16 }, (_, i) => {
  const h = (n, b) => { let f = 1, r = 0; while (n > 0) { f /= b; r += f * (n % b); n = Math.floor(n / b); } return r; };
  return [h(i + 1, 2) - 0.5, h(i + 1, 3) - 0.5];
});

export class Viewer {
  constructor(canvas, opts = {}) {
    this.canvas = canvas;
    this.opts = {
      manifest: '/scene/manifest.json', budget: 512 * 2 ** 20, deterministic: false, static: false,
      exactFilter: false, levelColors: false, maxLevel: Infinity, minLevel: -Infinity, scale: 1, fly: false,
      progressiveFrames: 16, ...opts,
    };
    this.levelColors = this.opts.levelColors;
    this.frame = 0;
    this.frameTimes = [];
    this.lastStats = {};
    this.dirty = true;
    this.explicitCamera = null;  // {pose, K} set through the API
    this.progressive = 0;
  }

  async init() {
    const url = new URL(this.opts.manifest, location.href).href;
    const res = await fetch(url);
    if (!res.ok) throw new Error(`manifest ${url}: HTTP ${res.status}`);
    const json = await res.json();
    this.scene = normalizeManifest(json, url);
    const dims = (layers) => (layers ? [layers[0].W.length, ...layers.map((l) => l.b.length)] : null);
    this.mlpDimsOf = dims;
    this.renderer = new Renderer(this.canvas, { exactFilter: this.opts.exactFilter, mlpDims: dims(this.scene.mlp) });
    this.timer = new FrameTimer(this.renderer.gl, { useQuery: this.opts.timerQuery });
    if (this.scene.mlpMode === 'shared') this.renderer.setMLPs([this.scene.mlp], 'shared');
    this.cache = new BlockCache({
      budget: this.opts.budget,
      load: (b, reserve) => this._loadBlock(b, reserve),
      free: (gpu) => this.renderer.freeBlock(gpu),
      onChange: () => { this.dirty = true; this.progressive = 0; },
    });
    this.controls = new Controls(this.canvas, () => { this.explicitCamera = null; this.dirty = true; this.progressive = 0; });
    this._initialView();
    if (this.opts.fly) this.controls.setMode('fly');
    return this.info();
  }

  info() {
    return {
      blocks: this.scene.blocks.size, levels: this.scene.levels, handover: this.scene.handover,
      accumFormat: this.renderer.accumFormat, budget: this.cache.budget, mlp: this.renderer.mlpDims,
      mlpMode: this.scene.mlpMode, render: this.scene.render, near: this.scene.near, background: this.scene.background,
      drawBuffersIndexed: !!this.renderer.extIndexed,
    };
  }

  _initialView() {
    const c = this.scene.camera;
    let eye = null, target = null;
    if (c) {
      const pose = c.c2w || c.pose;
      if (pose) {
        const P = toPose(pose);
        eye = poseCenter(P);
        target = add(eye, scale(poseAxis(P, 2), Math.max(1, Math.hypot(...eye))));
      }
      if (c.position || c.eye) eye = (c.position || c.eye).map(Number);
      if (c.target || c.look_at) target = (c.target || c.look_at).map(Number);
      const fov = c.fov_y_deg || c.fov_y || c.fov;
      if (fov) this.fovY = Number(fov);
    }
    if (!eye || !target) {
      // frame the finite cells of the roots from above at 45 degrees
      const xs = [], ys = [], zs = [];
      for (const b of this.scene.blocks.values()) {
        xs.push(b.cell[0], b.cell[1]); ys.push(b.cell[2], b.cell[3]);
        if (Number.isFinite(b.zRange[1])) zs.push(b.zRange[1]);
      }
      const cx = (Math.min(...xs) + Math.max(...xs)) / 2, cy = (Math.min(...ys) + Math.max(...ys)) / 2;
      const ext = Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys));
      target = [cx, cy, 0];
      eye = [cx + 0.9 * ext, cy - 0.6 * ext, 0.8 * ext + (zs.length ? Math.max(...zs) : 0)];
    }
    this.fovY = this.fovY || 50;
    this.controls.set(eye, target);
  }

  /** The camera of the next frame: {pose, K, center}. */
  camera() {
    if (this.explicitCamera) return this.explicitCamera;
    const v = this.controls.view();
    const r = this.canvas.getBoundingClientRect();
    const s = this.opts.scale;
    const w = Math.max(16, Math.round((r.width || 320) * s)), h = Math.max(16, Math.round((r.height || 240) * s));
    const pose = lookAt(v.eye, v.target);
    return { pose, K: intrinsicsFromFov(w, h, this.fovY), center: poseCenter(pose) };
  }

  setCamera(pose, intrinsics) {
    const P = toPose(pose);
    const K = checkIntrinsics(intrinsics);
    this.explicitCamera = { pose: P, K, center: poseCenter(P) };
    // keep the interactive controls in sync: orbit around where the view axis meets the ground
    const c = this.explicitCamera.center, f = poseAxis(P, 2);
    const t = f[2] < -1e-3 ? Math.min(-c[2] / f[2], 1e4) : 10;
    this.controls.set(c, add(c, scale(f, Math.max(t, 1e-3))));
    this.dirty = true;
    this.progressive = 0;
  }

  async _loadBlock(b, reserve) {
    const fetchBytes = async (u) => {
      const r = await fetch(u);
      if (!r.ok) throw new Error(`${u}: HTTP ${r.status}`);
      return r.arrayBuffer();
    };
    const dec = await decodeBlock(b.url, fetchBytes, `block ${b.id}`, b.files);
    reserve(gpuBytes(dec.params, dec.occupancy, dec.floorSize), dec.fetchedBytes);
    const gpu = this.renderer.uploadBlock(dec);
    return { gpu, bytes: gpu.bytes };
  }

  /** Level-of-detail cut, loads, draw list for a camera (no rendering). */
  plan(cam) {
    const planes = frustumPlanes(cam.pose, cam.K, this.scene.near);
    const sel = selectCut(this.scene, cam.center, planes, this.cache.budget,
      { maxLevel: this.opts.maxLevel, minLevel: this.opts.minLevel });
    // load order: coarsest first, then nearest
    const dist = new Map(sel.visible.map((b) => [b.id, blockDistance(b, cam.center)]));
    const want = sel.visible.slice().sort((a, b) => (b.level - a.level) || dist.get(a.id) - dist.get(b.id));
    this.cache.request(want);
    const draws = buildDraws(this.scene, sel.visible, (id) => this.cache.isReady(id), cam.center);
    for (const d of draws) this.cache.touch(d.block.id);
    return { sel, draws };
  }

  /** Render one frame now with what is resident. */
  draw(cam, { jitter = [0, 0] } = {}) {
    const t0 = performance.now();
    const { sel, draws } = this.plan(cam);
    const items = draws.map((d) => ({
      gpu: this.cache.get(d.block.id), center: d.block.center, scale: d.block.scale, clip: d.clip,
      floor: d.block.floor,
      tint: this.levelColors ? [...LEVEL_TINTS[d.block.level % LEVEL_TINTS.length], 0.55] : [0, 0, 0, 0],
    }));
    if (this.scene.mlpMode === 'per_block' && items.length) {
      // each draw's own MLP (its scene_params.json), indexed by draw position
      const layers = items.map((it) => it.gpu.params.mlp);
      if (!this.renderer.mlpDims) this.renderer.setMLPDims(this.mlpDimsOf(layers.find(Boolean)));
      this.renderer.setMLPs(layers, draws.map((d) => d.block.id).join(','));
    }
    this.renderer.render(cam, items, {
      settings: this.scene.render, mlpMode: this.scene.mlpMode, jitter, toCanvas: false, maxSamples: this.opts.maxSamples,
    });
    this.frame++;
    const cpuMs = performance.now() - t0;
    const complete = draws.length === sel.visible.length && draws.every((d) => !d.fallback && d.block === d.region);
    this.lastStats = {
      frame: this.frame,
      cpuMs,
      cut: sel.cut.map((b) => b.id),
      visible: sel.visible.map((b) => b.id),
      drawn: draws.map((d) => ({ id: d.block.id, region: d.region.id, level: d.block.level, clip: d.clip, fallback: d.fallback || null })),
      complete,
      estimatedCutBytes: sel.estimatedBytes,
      refinementsRefused: sel.refused,
    };
    return complete;
  }

  stats() {
    const c = this.cache.counters;
    const ft = this.frameTimes.slice(-30);
    const avg = ft.length ? ft.reduce((a, b) => a + b, 0) / ft.length : 0;
    const levels = {};
    for (const d of this.lastStats.drawn || []) levels[d.level] = (levels[d.level] || 0) + 1;
    return {
      ...this.lastStats,
      levelsDrawn: levels,
      submitMs: avg,
      frameMs: this.timer.ms,
      fps: this.timer.ms ? 1000 / this.timer.ms : null,
      frameTimeMethod: this.timer.method,
      budget: this.cache.budget,
      residentBytes: this.cache.residentBytes,
      residentBlocks: this.cache.residentBlocks,
      resident: [...this.cache.entries.values()].filter((e) => e.state === 'ready').map((e) => e.block.id),
      inFlight: this.cache.inFlight,
      bytesFetched: c.bytesFetched,
      blocksLoaded: c.blocksLoaded,
      blocksEvicted: c.blocksEvicted,
      peakResidentBytes: c.peakResidentBytes,
      peakResidentBlocks: c.peakResidentBlocks,
      refusedOverBudget: c.refusedOverBudget,
      loadFailures: c.loadFailures,
      errors: this.cache.errors.slice(-5),
      accumFormat: this.renderer.accumFormat,
      levelColors: this.levelColors,
      mode: this.controls.mode,
    };
  }

  /**
   * One deterministic frame (no jitter). With `wait`, loads whatever the frame needs first and
   * re-plans until the cut is resident (or nothing more can load), then renders.
   */
  async renderOnce({ wait = true, maxRounds = 64 } = {}) {
    const cam = this.camera();
    if (wait) {
      for (let i = 0; i < maxRounds; i++) {
        this.plan(cam);
        if (!this.cache.inFlight) break;
        await this.cache.idle();
      }
    }
    const t0 = performance.now();
    this.draw(cam);
    this.renderer.present();
    this.frameTimes.push(performance.now() - t0);
    this.renderer.readPixel();  // a readback waits for the GPU (finish() may return early)
    const ms = performance.now() - t0;
    this.dirty = false;
    const stats = { ...this.stats(), gpuFrameMs: ms };
    if (this.hud) this.hud(stats, true);
    return stats;
  }

  /** Time `n` frames of the current camera (everything resident): mean/median ms per frame. */
  async benchmark(n = 10) {
    await this.renderOnce({ wait: true });
    const cam = this.camera();
    const times = [];
    for (let i = 0; i < n; i++) {
      const t0 = performance.now();
      this.draw(cam);
      this.renderer.present();
      this.renderer.readPixel();  // forces completion (finish() may return early on some drivers)
      times.push(performance.now() - t0);
    }
    times.sort((a, b) => a - b);
    return { n, meanMs: times.reduce((a, b) => a + b, 0) / n, medianMs: times[Math.floor(n / 2)], minMs: times[0], maxMs: times[n - 1] };
  }

  /** The last final image, Float32 RGBA rows top to bottom, unclipped. */
  readPixels() {
    const t = this.renderer.targets;
    return { width: t.w, height: t.h, data: this.renderer.readFinal() };
  }

  /** Animation loop: renders when something changed; progressive jitter when still. */
  start(hud) {
    let last = performance.now();
    const tick = (now) => {
      const dt = Math.min(0.1, (now - last) / 1000);
      last = now;
      if (this.controls.update(dt)) { this.explicitCamera = null; this.dirty = true; this.progressive = 0; }
      const stillLoading = this.cache.inFlight > 0;
      const refine = !this.opts.deterministic && this.progressive > 0 && this.progressive < this.opts.progressiveFrames;
      if (this.dirty || refine || stillLoading) {
        const t0 = performance.now();
        this.timer.begin();
        const cam = this.camera();
        const n = this.dirty || stillLoading ? 0 : this.progressive;
        const jitter = this.opts.deterministic || n === 0 ? [0, 0] : HALTON[n % HALTON.length];
        this.draw(cam, { jitter });
        this.renderer.accumulate(n);
        this.renderer.presentAverage();
        this.frameTimes.push(performance.now() - t0);  // CPU time to submit, before any readback
        this.timer.end(t0, () => this.renderer.readPixel());
        if (this.frameTimes.length > 120) this.frameTimes.splice(0, 60);
        this.progressive = n + 1;
        this.dirty = false;
      }
      else this.timer.poll();
      if (hud) hud(this.stats());
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  }
}

function parseQuery() {
  const q = new URLSearchParams(location.search);
  const flag = (k) => ['1', 'true', 'yes', 'on'].includes((q.get(k) || '').toLowerCase());
  const o = {};
  if (q.get('manifest')) o.manifest = q.get('manifest');
  if (q.get('budget_mb')) o.budget = Math.round(Number(q.get('budget_mb')) * 2 ** 20);
  if (q.get('budget')) o.budget = Math.round(Number(q.get('budget')));
  o.deterministic = flag('deterministic');
  o.static = flag('static');
  o.exactFilter = flag('exact_filter');
  o.levelColors = flag('levels');
  o.fly = flag('fly');
  if (q.get('max_level')) o.maxLevel = Number(q.get('max_level'));
  if (q.get('min_level')) o.minLevel = Number(q.get('min_level'));
  if (q.get('scale')) o.scale = Number(q.get('scale'));
  if (q.get('max_samples')) o.maxSamples = Number(q.get('max_samples'));  // debug: cap samples per block ray
  if (q.get('timer_query')) o.timerQuery = flag('timer_query');  // timer_query=0: time frames by readback
  return o;
}

function fmtBytes(b) {
  return b >= 2 ** 20 ? `${(b / 2 ** 20).toFixed(1)} MB` : `${(b / 1024).toFixed(0)} KB`;
}

function makeHud(viewer) {
  const el = document.getElementById('hud');
  if (!el) return null;
  const text = el.querySelector('.stats');
  const lv = el.querySelector('#levelToggle');
  const mode = el.querySelector('#modeToggle');
  if (lv) {
    lv.checked = viewer.levelColors;
    lv.addEventListener('change', () => { viewer.levelColors = lv.checked; viewer.dirty = true; viewer.progressive = 0; });
  }
  if (mode) mode.addEventListener('click', () => viewer.controls.setMode(viewer.controls.mode === 'orbit' ? 'fly' : 'orbit'));
  window.addEventListener('keydown', (e) => {
    if (e.key === 'l' || e.key === 'L') { viewer.levelColors = !viewer.levelColors; if (lv) lv.checked = viewer.levelColors; viewer.dirty = true; viewer.progressive = 0; }
    if (e.key === 'f' || e.key === 'F') viewer.controls.setMode(viewer.controls.mode === 'orbit' ? 'fly' : 'orbit');
  });
  let lastUpdate = 0;
  return (s, force = false) => {
    const now = performance.now();
    if (!force && now - lastUpdate < 250) return;
    lastUpdate = now;
    const levels = Object.entries(s.levelsDrawn).map(([l, n]) => `L${l}:${n}`).join(' ');
    const frameMs = s.gpuFrameMs ?? s.frameMs;  // renderOnce times its frame to the readback
    const fps = (ms) => { const f = 1000 / ms; return f >= 10 ? f.toFixed(0) : f.toFixed(2); };
    const ms = (v) => (v >= 1000 ? `${(v / 1000).toFixed(2)} s` : `${v.toFixed(1)} ms`);
    text.textContent =
      (frameMs != null ? `${fps(frameMs)} fps (${ms(frameMs)}/frame until the GPU is done; ${s.gpuFrameMs != null ? 'readback' : s.frameTimeMethod})\n`
        : `fps: measuring (${s.frameTimeMethod})\n`) +
      `CPU ${ms(s.submitMs)}/frame to submit\n` +
      `blocks: ${(s.drawn || []).length} drawn [${levels}], ${s.residentBlocks} resident${s.inFlight ? `, ${s.inFlight} loading` : ''}\n` +
      `GPU ${fmtBytes(s.residentBytes)} of ${fmtBytes(s.budget)}, fetched ${fmtBytes(s.bytesFetched)}\n` +
      `${s.mode} (F) · level colours ${s.levelColors ? 'on' : 'off'} (L)`;
    if (mode) mode.textContent = s.mode === 'orbit' ? 'fly' : 'orbit';
    if (lv) lv.checked = s.levelColors;
  };
}

async function boot() {
  const canvas = document.getElementById('view');
  const opts = parseQuery();
  const viewer = new Viewer(canvas, opts);
  let resolveReady, rejectReady;
  const ready = new Promise((res, rej) => { resolveReady = res; rejectReady = rej; });
  window.cityweb = {
    ready,
    viewer,
    setCamera: (pose, intrinsics) => viewer.setCamera(pose, intrinsics),
    renderOnce: (o) => viewer.renderOnce(o),
    stats: () => viewer.stats(),
    readPixels: () => { const r = viewer.readPixels(); return { width: r.width, height: r.height, data: Array.from(r.data) }; },
    setBudget: (bytes) => { viewer.cache.budget = bytes; viewer.dirty = true; },
    setLevelColors: (on) => { viewer.levelColors = !!on; viewer.dirty = true; },
    setMode: (m) => viewer.controls.setMode(m),
    benchmark: (n) => viewer.benchmark(n),
    clearCache: () => viewer.cache.clear(true),
    info: () => viewer.info(),
  };
  try {
    const info = await viewer.init();
    const status = document.getElementById('status');
    if (status) status.textContent = '';
    if (!opts.static) viewer.start(makeHud(viewer));
    else { const h = makeHud(viewer); if (h) viewer.hud = h; }
    resolveReady(info);
  } catch (err) {
    const status = document.getElementById('status');
    if (status) status.textContent = `error: ${err.message}`;
    console.error(err);
    rejectReady(err);
  }
}

boot();
