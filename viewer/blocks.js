// Loading baked blocks (MERF file set, see docs/format.md and workers/bake.py) and the
// GPU-memory-bounded LRU cache of resident blocks.

import { decodePNG } from './png.js';

export const OCC_FACTORS = [4, 8, 16, 32, 64, 128];  // 4 is ours; MERF's viewer reads 8 to 128

/** Join a folder URL and a file name. */
function urlJoin(base, name) {
  return base.endsWith('/') ? base + name : `${base}/${name}`;
}

/** Parse scene_params.json into the numbers the renderer needs. */
export function parseParams(p, where) {
  const need = (k) => {
    if (!(k in p)) throw new Error(`${where}: scene_params.json lacks ${k}`);
    return p[k];
  };
  const S = Number(need('sparse_grid_resolution'));
  const T = Number(need('triplane_resolution'));
  const B = Number(p.data_block_size ?? 8);
  const out = {
    S, T, B, N: S > 0 ? S / B : 0,
    rangeDensity: need('range_density').map(Number),
    rangeFeatures: need('range_features').map(Number),
    R: T > 0 ? T : S,
  };
  if (S > 0) {
    out.atlas = [Number(need('atlas_width')), Number(need('atlas_height')), Number(need('atlas_depth'))];
    out.numSlices = Number(p.num_slices ?? out.atlas[2]);
    if (Number(p.slice_depth ?? 1) !== 1) throw new Error(`${where}: slice_depth ${p.slice_depth} not supported (1 expected)`);
  }
  if (!(out.R > 0)) throw new Error(`${where}: neither triplanes nor a sparse grid`);
  const layers = [];
  for (let i = 0; `${i}_weights` in p; i++) layers.push({ W: p[`${i}_weights`], b: p[`${i}_bias`] });
  out.mlp = layers.length ? layers : null;
  return out;
}

/** Texture bytes a decoded block will allocate (what the budget counts); `floorSize` [w, h] or null. */
export function gpuBytes(params, occupancy, floorSize = null) {
  const p = params;
  let b = floorSize ? 2 * floorSize[0] * floorSize[1] * 4 : 0;
  if (p.T > 0) b += 2 * 3 * p.T * p.T * 4;
  if (p.S > 0) b += 2 * p.atlas[0] * p.atlas[1] * p.atlas[2] * 4 + p.N ** 3 * 3;
  for (const f of OCC_FACTORS) {
    const v = occupancy ? (occupancy[f] ? occupancy[f].v : 0) : Math.ceil(p.R / f);
    b += v ** 3;
  }
  return b;
}

/**
 * Fetch and decode one block folder. Returns {params, planeRGBD, planeFeat, atlasRGBD, atlasFeat,
 * index, occupancy: {f: {v, data}}, floorRGB, floorFeat, floorSize, fetchedBytes, files}.
 * `fetchFn(url) -> ArrayBuffer`; `files` (the manifest's list, or null) tells whether the optional
 * finest occupancy grid and the floor are there.
 */
export async function decodeBlock(folderUrl, fetchBytes, where, files = null) {
  let fetched = 0;
  const get = async (name) => {
    const buf = await fetchBytes(urlJoin(folderUrl, name));
    fetched += buf.byteLength;
    return buf;
  };
  const paramsBuf = await get('scene_params.json');
  const params = parseParams(JSON.parse(new TextDecoder().decode(paramsBuf)), where);
  const out = { params, occupancy: {} };
  const jobs = [];
  const png = async (name, want) => decodePNG(await get(name), want, `${where}/${name}`);
  const expect = (img, w, h, name) => {
    if (img.width !== w || img.height !== h) throw new Error(`${where}/${name}: ${img.width}x${img.height}, expected ${w}x${h}`);
  };
  if (params.T > 0) {
    const T = params.T, layer = T * T * 4;
    out.planeRGBD = new Uint8Array(3 * layer);
    out.planeFeat = new Uint8Array(3 * layer);
    for (let k = 0; k < 3; k++) {
      for (const [kind, dst] of [['rgb_and_density', out.planeRGBD], ['features', out.planeFeat]]) {
        const name = `plane_${kind}_${k}.png`;
        jobs.push(png(name, 4).then((img) => { expect(img, T, T, name); dst.set(img.data, k * layer); }));
      }
    }
  }
  if (params.S > 0) {
    const [W, H, D] = params.atlas, slice = W * H * 4;
    out.atlasRGBD = new Uint8Array(D * slice);
    out.atlasFeat = new Uint8Array(D * slice);
    for (let z = 0; z < D; z++) {
      const nnn = String(z).padStart(3, '0');
      for (const [kind, dst] of [['rgb_and_density', out.atlasRGBD], ['features', out.atlasFeat]]) {
        const name = `sparse_grid_${kind}_${nnn}.png`;
        jobs.push(png(name, 4).then((img) => { expect(img, W, H, name); dst.set(img.data, z * slice); }));
      }
    }
    const N = params.N;
    jobs.push(png('sparse_grid_block_indices.png', 3).then((img) => {
      expect(img, N, N * N, 'sparse_grid_block_indices.png');
      out.index = img.data;
    }));
  }
  if (files && files.includes('floor_rgb.png')) {  // the floor (docs/format.md §3): rgb + 255, features
    for (const [name, key] of [['floor_rgb.png', 'floorRGB'], ['floor_features.png', 'floorFeat']]) {
      jobs.push(png(name, 4).then((img) => {
        if (out.floorSize && (img.width !== out.floorSize[0] || img.height !== out.floorSize[1])) {
          throw new Error(`${where}/${name}: ${img.width}x${img.height}, expected ${out.floorSize[0]}x${out.floorSize[1]}`);
        }
        out.floorSize = [img.width, img.height];
        out[key] = img.data;
      }));
    }
  }
  for (const f of OCC_FACTORS) {
    const v = Math.ceil(params.R / f), name = `occupancy_grid_${f}.png`;
    if (f === OCC_FACTORS[0] && files && !files.includes(name)) continue;  // a plain MERF block
    jobs.push(png(name, 1).then((img) => {
      expect(img, v, v * v, name);
      out.occupancy[f] = { v, data: img.data };
    }));
  }
  await Promise.all(jobs);
  out.occupancy = combineOccupancy(out.occupancy);
  out.fetchedBytes = fetched;
  return out;
}

/**
 * The reference masks a sample when any occupancy grid is empty at it. Equivalent grids that
 * also nest exactly: the finest grid ANDed with every coarser one (cells nest: factors are powers
 * of two, boundaries at multiples of voxel * f, indices clamped alike), and the coarser grids
 * rebuilt as its max-pools. Then "empty in the finest" decides the mask, and an empty coarse cell
 * is empty throughout (a safe jump). Returns {f: {v, data}} like the input.
 */
export function combineOccupancy(occ) {
  const fs = OCC_FACTORS.filter((f) => occ[f]);
  if (!fs.length) return occ;
  const f0 = fs[0], fine = occ[f0], v0 = fine.v;
  const comb = new Uint8Array(v0 * v0 * v0);
  const idx = (g, i, j, k) => (k * g + j) * g + i;  // PNG layout: x fastest, then y, then z
  for (let k = 0; k < v0; k++) {
    for (let j = 0; j < v0; j++) {
      for (let i = 0; i < v0; i++) {
        let on = fine.data[idx(v0, i, j, k)] ? 1 : 0;
        for (const f of fs.slice(1)) {
          if (!on) break;
          const g = occ[f].v, r = f / f0;
          const ci = Math.min(Math.floor(i / r), g - 1), cj = Math.min(Math.floor(j / r), g - 1), ck = Math.min(Math.floor(k / r), g - 1);
          on = occ[f].data[idx(g, ci, cj, ck)] ? 1 : 0;
        }
        comb[idx(v0, i, j, k)] = on;
      }
    }
  }
  const out = { [f0]: { v: v0, data: comb } };
  for (const f of fs.slice(1)) {
    const g = occ[f].v, r = f / f0;
    const d = new Uint8Array(g * g * g);
    for (let k = 0; k < v0; k++) {
      for (let j = 0; j < v0; j++) {
        for (let i = 0; i < v0; i++) {
          if (!comb[idx(v0, i, j, k)]) continue;
          d[idx(g, Math.min(Math.floor(i / r), g - 1), Math.min(Math.floor(j / r), g - 1), Math.min(Math.floor(k / r), g - 1))] = 1;
        }
      }
    }
    out[f] = { v: g, data: d };
  }
  return out;
}

class BudgetError extends Error {}

/**
 * LRU cache of GPU-resident blocks under a byte budget. The budget counts texture bytes
 * (reserved from the manifest's estimate while a block is in flight, then the exact bytes);
 * resident + in-flight bytes never exceed it.
 */
export class BlockCache {
  constructor({ budget, load, free, maxInFlight = 4, onChange = null }) {
    this.budget = budget;
    this.load = load;           // async (block) -> {gpu, bytes, fetchedBytes}
    this.free = free;           // (gpu) -> void
    this.maxInFlight = maxInFlight;
    this.onChange = onChange;
    this.entries = new Map();   // id -> {block, state: 'loading'|'ready'|'failed', bytes, gpu, lastUsed, promise}
    this.clock = 0;
    this.counters = {
      bytesFetched: 0, blocksLoaded: 0, blocksEvicted: 0, loadFailures: 0,
      peakResidentBytes: 0, peakResidentBlocks: 0, refusedOverBudget: 0,
    };
    this.errors = [];
  }

  get residentBytes() {
    let b = 0;
    for (const e of this.entries.values()) if (e.state !== 'failed') b += e.bytes;
    return b;
  }

  get residentBlocks() {
    let n = 0;
    for (const e of this.entries.values()) if (e.state === 'ready') n++;
    return n;
  }

  get inFlight() {
    let n = 0;
    for (const e of this.entries.values()) if (e.state === 'loading') n++;
    return n;
  }

  isReady(id) { const e = this.entries.get(id); return !!e && e.state === 'ready'; }
  get(id) { const e = this.entries.get(id); return e && e.state === 'ready' ? e.gpu : null; }
  touch(id) { const e = this.entries.get(id); if (e) e.lastUsed = ++this.clock; }

  /** Evict least-recently-used ready blocks outside `keep` until `need` more bytes fit. */
  _makeRoom(need, keep) {
    if (this.residentBytes + need <= this.budget) return true;
    const victims = [...this.entries.values()]
      .filter((e) => e.state === 'ready' && !keep.has(e.block.id))
      .sort((a, b) => a.lastUsed - b.lastUsed);
    for (const v of victims) {
      if (this.residentBytes + need <= this.budget) break;
      this._evict(v);
    }
    return this.residentBytes + need <= this.budget;
  }

  _evict(e) {
    this.free(e.gpu);
    this.entries.delete(e.block.id);
    this.counters.blocksEvicted++;
  }

  _peak() {
    this.counters.peakResidentBytes = Math.max(this.counters.peakResidentBytes, this.residentBytes);
    this.counters.peakResidentBlocks = Math.max(this.counters.peakResidentBlocks, this.residentBlocks);
  }

  /**
   * Make the blocks of `wanted` (priority order: first = most needed) resident as far as the
   * budget allows. `keep`: ids that must not be evicted (the wanted set; fallbacks may go).
   * Returns the promises of the loads started.
   */
  request(wanted, keep = new Set(wanted.map((b) => b.id))) {
    const started = [];
    for (const b of wanted) {
      if (this.entries.has(b.id)) {
        const e = this.entries.get(b.id);
        if (e.state === 'failed') continue;
        e.lastUsed = ++this.clock;
        continue;
      }
      if (this.inFlight >= this.maxInFlight) break;
      const estimate = Math.max(1, b.vram || 0);
      if (estimate > this.budget || !this._makeRoom(estimate, keep)) { this.counters.refusedOverBudget++; continue; }
      const e = { block: b, state: 'loading', bytes: estimate, gpu: null, lastUsed: ++this.clock };
      this.entries.set(b.id, e);
      e.promise = this._load(e, keep);
      started.push(e.promise);
    }
    this._peak();
    return started;
  }

  async _load(e, keep) {
    try {
      const r = await this.load(e.block, (exactBytes, fetchedBytes) => {
        // called after decoding, before any GPU upload: re-reserve the exact size
        this.counters.bytesFetched += fetchedBytes;
        const delta = exactBytes - e.bytes;
        if (delta > 0 && !this._makeRoom(delta, new Set([...keep, e.block.id]))) {
          throw new BudgetError(`block ${e.block.id}: ${exactBytes} texture bytes do not fit the budget`);
        }
        e.bytes = exactBytes;
        return true;
      });
      if (!this.entries.has(e.block.id)) { this.free(r.gpu); return; }  // dropped meanwhile
      e.gpu = r.gpu;
      e.bytes = r.bytes;
      e.state = 'ready';
      this.counters.blocksLoaded++;
    } catch (err) {
      if (err instanceof BudgetError) {
        // not a failure: forget it, a later frame retries when memory frees up
        this.entries.delete(e.block.id);
        this.counters.refusedOverBudget++;
      } else {
        e.state = 'failed';
        e.bytes = 0;
        this.counters.loadFailures++;
        this.errors.push(String(err && err.message ? err.message : err));
      }
    }
    this._peak();
    if (this.onChange) this.onChange();
  }

  /** Forget failed entries (so they may be retried) and free everything if `all`. */
  clear(all = false) {
    for (const e of [...this.entries.values()]) {
      if (e.state === 'failed' || (all && e.state === 'ready')) {
        if (e.state === 'ready') this._evict(e); else this.entries.delete(e.block.id);
      }
    }
  }

  /** Resolve when no load is in flight. */
  async idle() {
    for (;;) {
      const p = [...this.entries.values()].filter((e) => e.state === 'loading').map((e) => e.promise);
      if (!p.length) return;
      await Promise.allSettled(p);
    }
  }
}
