// The scene: manifest normalization, level-of-detail selection, frustum culling and the draw list.

import { boxInFrustum, distanceToBox } from './camera.js';
import { visibilityOrder } from './order.js';

const INF = Infinity;

function num(v, where) {
  const x = Number(v);
  if (!Number.isFinite(x)) throw new Error(`${where}: expected a finite number, got ${JSON.stringify(v)}`);
  return x;
}

/** [xmin, xmax, ymin, ymax] with null meaning unbounded (-inf for a min, +inf for a max). */
function rect(r, where) {
  if (!Array.isArray(r) || r.length !== 4) throw new Error(`${where}: expected [xmin, xmax, ymin, ymax]`);
  return r.map((v, i) => (v === null || v === undefined ? (i % 2 ? INF : -INF) : Number(v)));
}

function first(obj, keys) {
  for (const k of keys) if (obj && obj[k] !== undefined && obj[k] !== null) return obj[k];
  return undefined;
}

/** MERF-keyed MLP ({i}_weights [in][out], {i}_bias) or a list of {weights, bias} -> layers. */
export function mlpLayers(m) {
  if (!m) return null;
  if (m.mode !== undefined) return m.mode === 'shared' ? mlpLayers(m.weights) : null;
  if (Array.isArray(m)) return m.map((l) => ({ W: l.weights || l.W, b: l.bias || l.b }));
  if (m.layers) return mlpLayers(m.layers);
  const layers = [];
  for (let i = 0; `${i}_weights` in m; i++) layers.push({ W: m[`${i}_weights`], b: m[`${i}_bias`] });
  return layers.length ? layers : null;
}

/**
 * Normalize a manifest (workers/schemas/manifest.schema.json) into the viewer's structures.
 * `baseUrl`: the manifest's URL; block folders resolve against it.
 */
export function normalizeManifest(m, baseUrl) {
  if (!m || typeof m !== 'object') throw new Error('manifest: not a JSON object');
  const blocksIn = m.blocks;
  if (!Array.isArray(blocksIn) || !blocksIn.length) throw new Error('manifest: no blocks');
  const blocks = new Map();
  for (const [k, b] of blocksIn.entries()) {
    const where = `manifest.blocks[${k}]`;
    if (!b.id) throw new Error(`${where}: missing id`);
    const cell = rect(first(b, ['cell']), `${where}.cell`);
    const owned = rect(first(b, ['owned', 'cell']), `${where}.owned`);
    const frame = b.local_frame || b.frame || {};
    const center = first(frame, ['center']) ?? b.center;
    const scale = first(frame, ['scale']) ?? b.scale;
    if (!Array.isArray(center) || center.length !== 3) throw new Error(`${where}: local frame centre missing`);
    const folder = first(b, ['folder', 'assets', 'asset_folder', 'path', 'url']);
    if (typeof folder !== 'string') throw new Error(`${where}: asset folder missing`);
    const z = first(b, ['z_range', 'zrange']) || [-INF, INF];
    blocks.set(String(b.id), {
      id: String(b.id),
      level: num(b.level ?? 0, `${where}.level`),
      cell,
      owned,
      zRange: [Number(z[0]), Number(z[1])],
      center: center.map((v, i) => num(v, `${where}.center[${i}]`)),
      scale: num(scale, `${where}.scale`),
      parent: b.parent ?? null,
      children: (b.children || []).map(String),
      url: new URL(folder.endsWith('/') ? folder : folder + '/', baseUrl).href,
      bytes: Number(first(b, ['bytes', 'disk_bytes']) ?? 0),
      vram: Number(first(b, ['vram_bytes', 'estimated_vram', 'vram', 'estimated_vram_bytes']) ?? 0),
      files: Array.isArray(b.files) ? b.files.map(String) : null,  // null: not listed, fetch all
      floor: b.floor ? { z: num(b.floor.z, `${where}.floor.z`), rect: b.floor.rect.map((v, i) => num(v, `${where}.floor.rect[${i}]`)) } : null,
    });
  }
  for (const b of blocks.values()) {
    if (b.parent !== null && !blocks.has(String(b.parent))) b.parent = null;
    else if (b.parent !== null) b.parent = String(b.parent);
    b.children = b.children.filter((c) => blocks.has(c));
  }
  // handover distances: level l's blocks are refined into level l-1 closer than handover[l-1]
  const levelsIn = m.levels || [];
  const levelIds = [...new Set([...blocks.values()].map((b) => b.level))].sort((a, b) => a - b);
  const handover = {};
  const hv = m.handover_distances || m.handover;
  for (const l of levelIds) {
    let d;
    const lv = Array.isArray(levelsIn) ? levelsIn.find((x) => Number(x.level) === l) : null;
    if (lv) d = first(lv, ['handover_distance', 'handover', 'max_distance']);
    if (d === undefined && hv) d = Array.isArray(hv) ? hv[levelIds.indexOf(l)] : hv[String(l)];
    handover[l] = d === undefined || d === null ? INF : Number(d);
  }
  const render = { ...(m.render || {}) };
  render.near = Number(first(render, ['near']) ?? first(m, ['near']) ?? 0.2);
  render.background = first(render, ['background']) || first(m, ['background']) || [1, 1, 1];
  render.step_mult = Number(render.step_mult ?? 1);
  const dm = first(m, ['deferred_mlp', 'mlp', 'shared_mlp']);
  let mlpMode = 'none';
  if (dm && dm.mode) mlpMode = dm.mode;
  else if (dm) mlpMode = 'shared';
  const shared = mlpLayers(dm);
  if (mlpMode === 'shared' && !shared) throw new Error('manifest.deferred_mlp: mode shared without weights');
  return {
    raw: m,
    blocks,
    levels: levelIds,
    handover,
    roots: [...blocks.values()].filter((b) => b.parent === null),
    mlp: shared,
    mlpMode,
    render,
    near: render.near,
    background: render.background,
    camera: first(m, ['default_camera', 'camera']) || null,
  };
}

/** Do the children's owned rectangles tile the parent's exactly? (else never refine into them) */
export function childrenTile(parent, kids) {
  if (!kids.length) return false;
  const xs = [...new Set(kids.flatMap((k) => [k.owned[0], k.owned[1]]))].sort((a, b) => a - b);
  const ys = [...new Set(kids.flatMap((k) => [k.owned[2], k.owned[3]]))].sort((a, b) => a - b);
  const P = parent.owned;
  if (xs[0] !== P[0] || xs[xs.length - 1] !== P[1] || ys[0] !== P[2] || ys[ys.length - 1] !== P[3]) return false;
  const mid = (a, b) => (Number.isFinite(a) && Number.isFinite(b) ? (a + b) / 2 : Number.isFinite(a) ? a + 1 : b - 1);
  for (let i = 0; i + 1 < xs.length; i++) {
    for (let j = 0; j + 1 < ys.length; j++) {
      const x = mid(xs[i], xs[i + 1]), y = mid(ys[j], ys[j + 1]);
      const n = kids.filter((k) => x > k.owned[0] && x < k.owned[1] && y > k.owned[2] && y < k.owned[3]).length;
      if (n !== 1) return false;
    }
  }
  return true;
}

/** Distance used for level selection: camera to the block's core cell x z range box. */
export function blockDistance(b, camPos) {
  const z0 = Number.isFinite(b.zRange[0]) ? b.zRange[0] : -1e30;
  const z1 = Number.isFinite(b.zRange[1]) ? b.zRange[1] : 1e30;
  return distanceToBox(camPos, [b.cell[0], b.cell[1], b.cell[2], b.cell[3], z0, z1]);
}

/**
 * Culling box: the owned prism from the bottom of the block's z range up (unbounded upward: a
 * block may hold content above its z range, e.g. sky in its far field). What lies below the z
 * range is under the ground, hidden by it, so a view that meets a block only there skips it.
 */
export function blockVisible(b, planes) {
  const z0 = Number.isFinite(b.zRange[0]) ? b.zRange[0] : -INF;
  return boxInFrustum(planes, [b.owned[0], b.owned[1], b.owned[2], b.owned[3], z0, INF]);
}

/**
 * Level-of-detail cut: start from the coarsest blocks (the roots) and refine, nearest first,
 * every visible block closer than its level's handover distance whose children tile it, until
 * a refinement would take the visible cut's estimated bytes over `budget` (then stop, so that
 * detail never drops near the camera while it stays far away). Returns {cut, visible, refused}.
 */
export function selectCut(scene, camPos, planes, budget, { maxLevel = INF, minLevel = -INF } = {}) {
  const vis = new Map();
  const isVis = (b) => {
    if (!vis.has(b.id)) vis.set(b.id, blockVisible(b, planes));
    return vis.get(b.id);
  };
  const cost = (b) => (isVis(b) ? Math.max(b.vram, 1) : 0);
  const cut = new Set(scene.roots.map((b) => b.id));
  let total = 0;
  for (const id of cut) total += cost(scene.blocks.get(id));
  const heap = [];
  const consider = (b) => {
    if (!isVis(b) || !b.children.length || b.level <= minLevel) return;
    const kids = b.children.map((c) => scene.blocks.get(c));
    const below = kids[0].level;
    const d = blockDistance(b, camPos);
    const want = b.level > maxLevel || d < (scene.handover[below] ?? INF);
    if (want && childrenTile(b, kids)) heap.push({ b, kids, d });
  };
  for (const id of cut) consider(scene.blocks.get(id));
  let refused = 0;
  while (heap.length) {
    heap.sort((p, q) => q.d - p.d || (q.b.id < p.b.id ? -1 : 1));
    const { b, kids } = heap.pop();
    const delta = kids.reduce((s, k) => s + cost(k), 0) - cost(b);
    // over budget: stop refining (nearer blocks never stay coarser than farther ones)
    if (total + delta > budget && b.level <= maxLevel) { refused += 1 + heap.length; break; }
    cut.delete(b.id);
    for (const k of kids) { cut.add(k.id); consider(k); }
    total += delta;
  }
  const blocks = [...cut].map((id) => scene.blocks.get(id));
  return { cut: blocks, visible: blocks.filter(isVis), estimatedBytes: total, refused };
}

/**
 * Draws for a frame: each visible cut block, drawn with its own assets if resident, else with
 * its nearest resident ancestor clipped to the block's owned rectangle, else by its resident
 * descendants (recursively). Returns front-to-back {block (assets), region (the cut block),
 * clip} in exact visibility order of the clip rectangles.
 */
export function buildDraws(scene, visibleCut, isReady, camXY) {
  const out = [];
  const clipTo = (a, r) => [Math.max(a[0], r[0]), Math.min(a[1], r[1]), Math.max(a[2], r[2]), Math.min(a[3], r[3])];
  const anyReadyBelow = (b) => isReady(b.id) || b.children.some((c) => anyReadyBelow(scene.blocks.get(c)));
  const resolve = (b, clip, region) => {
    if (isReady(b.id)) { out.push({ block: b, region, clip }); return; }
    for (let p = b.parent; p !== null; p = scene.blocks.get(p).parent) {
      const a = scene.blocks.get(p);
      if (isReady(a.id)) { out.push({ block: a, region, clip, fallback: 'ancestor' }); return; }
    }
    const kids = b.children.map((c) => scene.blocks.get(c));
    if (kids.length && childrenTile(b, kids)) {
      for (const k of kids) {
        if (!anyReadyBelow(k)) continue;
        const c = clipTo(k.owned, clip);
        if (c[0] < c[1] && c[2] < c[3]) resolve(k, c, region);
      }
    }
  };
  for (const b of visibleCut) resolve(b, b.owned, b);
  const order = visibilityOrder(camXY, out.map((d) => d.clip));
  return order.map((i) => out[i]);
}
