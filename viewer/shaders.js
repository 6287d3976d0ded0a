// GLSL ES 3.00 sources. The block pass implements rules 1-7 of citymath/baked_render.py (the
// reference renderer) per pixel for one block; the final pass implements rules 9-10. Blending
// (rule 8) is done by the fixed-function blender, front to back, into float targets.

export const FULLSCREEN_VS = `#version 300 es
precision highp float;
// one triangle covering the viewport
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;

// Shared camera code: the pixel ray of rule "Per pixel" (OpenCV pinhole, pixel centres +0.5).
const CAMERA_GLSL = `
uniform vec2 uSize;          // canvas width, height in pixels
uniform vec4 uK;             // fx, fy, cx, cy
uniform vec2 uJitter;        // sub-pixel offset (0 when deterministic)
uniform mat3 uR;             // camera-to-world rotation (columns: right, down, forward)
// K^-1 (u, v, 1) for this fragment; u right, v down from the top-left corner
vec3 pixelCam() {
  vec2 uv = vec2(gl_FragCoord.x, uSize.y - gl_FragCoord.y) + uJitter;
  return vec3((uv.x - uK.z) / uK.x, (uv.y - uK.w) / uK.y, 1.0);
}
`;

export function blockFragmentShader({ exactFilter = false } = {}) {
  return `#version 300 es
precision highp float;
precision highp int;
precision highp sampler3D;
precision highp sampler2DArray;
precision highp usampler3D;
${CAMERA_GLSL}
uniform vec3 uOrigin;        // camera centre in the block's local frame: (o - center) * scale
uniform float uScale;        // local = world * scale (t too)
uniform float uNear;         // z-depth of the near plane, world units
uniform vec4 uBox;           // owned prism in local xy: xmin, xmax, ymin, ymax (+-1e30 unbounded)
uniform float uTFar;         // 1e7 local
uniform float uStep;         // contracted step delta = 4 / (R * step_mult)
uniform float uVoxel;        // 4 / R (R = triplane resolution if any, else sparse resolution)
uniform int uMaxSamples;

uniform bool uHasPlanes;
uniform bool uHasGrid;
uniform float uTriRes;       // T
uniform float uSparseVoxel;  // 4 / S
uniform float uBlockSize;    // B
uniform float uIndexRes;     // N = S / B
uniform vec3 uAtlasSize;     // atlas voxels (W, H, D)
uniform vec2 uRangeDensity;  // vmin, vmax
uniform vec2 uRangeFeatures;
uniform sampler2DArray uPlaneRGBD;   // T x T x 3, RGBA8: rgb, density
uniform sampler2DArray uPlaneFeat;   // T x T x 3, RGBA8: 4 features
uniform sampler3D uAtlasRGBD;        // W x H x D
uniform sampler3D uAtlasFeat;
uniform usampler3D uIndex;           // N^3, RGB8UI, 255 = empty
uniform usampler3D uOcc[5];          // the 5 finest of factors 128 .. 4 (coarse first)
uniform ivec3 uOccSize[5];
uniform float uOccCell[5];           // cell size in contracted units: voxel * f
uniform int uNumOcc;

uniform float uAlphaSkip;    // 0.5 / 255
uniform float uVisStop;      // 1 / 255
uniform vec2 uDensityClamp;  // pre-activation clamp before exp (manifest render.density_clamp)
uniform vec4 uTint;          // rgb tint, strength (level colouring)
uniform bool uDominance;     // per-block MLPs: track the block of largest blend weight
uniform highp sampler2D uDomPrev;  // copy of attachment 3 before this block: best w, best k, A
uniform float uDrawIndex;
uniform bool uHasFloor;      // rule 7b: the block's opaque floor
uniform float uFloorZ;       // its plane, local z
uniform vec4 uFloorRect;     // the local xy rectangle it covers: xmin, xmax, ymin, ymax
uniform highp sampler2D uFloorRGB;   // W x H RGBA8: rgb, 255
uniform highp sampler2D uFloorFeat;  // W x H RGBA8: 4 features

layout(location = 0) out vec4 outColor;   // C_k, a_k
layout(location = 1) out vec4 outFeat;    // F_k.xyz, a_k
layout(location = 2) out vec4 outFeat2;   // F_k.w, 0, 0, a_k
layout(location = 3) out vec4 outDom;     // best w, best draw index, A after this block (not blended)

const float BIG = 1e30;

// the floor's values (rule 7b): bilinear over texel centres, indices clamped, bytes / 255
vec4 floorFetch(highp sampler2D tex, vec2 t) {
  vec2 hi = vec2(textureSize(tex, 0)) - 1.0;
  t = clamp(t, vec2(0.0), hi);
  vec2 f0 = min(floor(t), hi);
  vec2 w = t - f0;
  ivec2 i0 = ivec2(f0), i1 = ivec2(min(f0 + 1.0, hi));
  return mix(mix(texelFetch(tex, i0, 0), texelFetch(tex, ivec2(i1.x, i0.y), 0), w.x),
             mix(texelFetch(tex, ivec2(i0.x, i1.y), 0), texelFetch(tex, i1, 0), w.x), w.y);
}

// --- de-quantized lookups (rule 5), p in the asset (MERF viewer) frame, [-2, 2]^3
${exactFilter ? `
vec4 tri3(sampler3D tex, vec3 a) {     // trilinear with clamped integer indices, exact weights
  ivec3 sz = textureSize(tex, 0);
  vec3 f0 = floor(a); vec3 f = a - f0; ivec3 i0 = ivec3(f0);
  vec4 acc = vec4(0.0);
  for (int k = 0; k < 8; k++) {
    ivec3 d = ivec3(k & 1, (k >> 1) & 1, (k >> 2) & 1);
    ivec3 ii = clamp(i0 + d, ivec3(0), sz - 1);
    vec3 w3 = mix(1.0 - f, f, vec3(d));
    acc += w3.x * w3.y * w3.z * texelFetch(tex, ii, 0);
  }
  return acc;
}
vec4 bil(sampler2DArray tex, vec2 t, int layer) {
  int T = textureSize(tex, 0).x;
  vec2 f0 = floor(t); vec2 f = t - f0; ivec2 i0 = ivec2(f0);
  vec4 acc = vec4(0.0);
  for (int k = 0; k < 4; k++) {
    ivec2 d = ivec2(k & 1, (k >> 1) & 1);
    ivec2 ii = clamp(i0 + d, ivec2(0), ivec2(T - 1));
    vec2 w2 = mix(1.0 - f, f, vec2(d));
    acc += w2.x * w2.y * texelFetch(tex, ivec3(ii, layer), 0);
  }
  return acc;
}
vec4 atlasFetch(sampler3D tex, vec3 a) { return tri3(tex, a); }
vec4 planeFetch(sampler2DArray tex, vec2 zab, int layer) { return bil(tex, (zab + 2.0) / (4.0 / uTriRes) - 0.5, layer); }
` : `
vec4 atlasFetch(sampler3D tex, vec3 a) { return texture(tex, (a + 0.5) / uAtlasSize); }
vec4 planeFetch(sampler2DArray tex, vec2 zab, int layer) { return texture(tex, vec3((zab + 2.0) * 0.25, float(layer))); }
`}

// atlas coordinate of p (voxel units) or a negative x when the sparse block is empty
vec3 atlasCoord(vec3 p) {
  vec3 g = max((p + 2.0) / uSparseVoxel - 0.5, 0.0);
  vec3 bmin = floor(g / uBlockSize) * uBlockSize;
  ivec3 bi = clamp(ivec3(bmin / uBlockSize), ivec3(0), ivec3(int(uIndexRes) - 1));
  uvec3 idx = texelFetch(uIndex, bi, 0).xyz;
  if (idx.x == 255u) return vec3(-1.0);
  return clamp(g - bmin, 0.0, uBlockSize) + vec3(idx) * (uBlockSize + 1.0);
}

float denorm(float q, vec2 r) { return r.x + q * (r.y - r.x); }
vec3 denorm3(vec3 q, vec2 r) { return r.x + q * (r.y - r.x); }
vec4 denorm4(vec4 q, vec2 r) { return r.x + q * (r.y - r.x); }
float sigmoid(float x) { return 1.0 / (1.0 + exp(-x)); }

// --- occupancy (rule 4): 0 = occupied; else the size index (0 = coarsest) of an empty cell
int emptyLevel(vec3 p, out vec3 cellLo, out float cellSize) {
  for (int l = 0; l < 5; l++) {
    if (l >= uNumOcc) break;
    ivec3 c = clamp(ivec3(floor((p + 2.0) / uOccCell[l])), ivec3(0), uOccSize[l] - 1);
    uint b;
    // sampler arrays need constant indices in GLSL ES 3.00
    if (l == 0) b = texelFetch(uOcc[0], c, 0).x;
    else if (l == 1) b = texelFetch(uOcc[1], c, 0).x;
    else if (l == 2) b = texelFetch(uOcc[2], c, 0).x;
    else if (l == 3) b = texelFetch(uOcc[3], c, 0).x;
    else b = texelFetch(uOcc[4], c, 0).x;
    if (b == 0u) { cellLo = vec3(c) * uOccCell[l] - 2.0; cellSize = uOccCell[l]; return l + 1; }
  }
  return 0;
}

// --- contraction with a given region's formula (one-sided), rule 2
vec3 contractIn(vec3 x, bool outside, int k, float sgn, out float w) {
  float xk = x[k];
  w = outside ? max(sgn * xk, 1.0) : 1.0;
  vec3 c = x / w;
  c[k] = outside ? sgn * (2.0 - 1.0 / w) : xk;
  return c;
}

#define CX(a, b) { float lo_ = min(cand[a], cand[b]); cand[b] = max(cand[a], cand[b]); cand[a] = lo_; }
float T[14];     // sorted breakpoints (local t)
float CUM[14];   // cumulative contracted arc length at each breakpoint
float WA[13];    // homogeneous weights at segment ends
float WB[13];
vec3 CA[13];     // contracted segment ends (training frame)
vec3 CB[13];

// t(s) within segment k at line parameter lam (Moebius map), as an offset from T[k]
float muOf(int k, float lam) {
  float ua = WA[k], ub = WB[k];
  return lam * ua / (lam * ua + (1.0 - lam) * ub);
}
float lamOf(int k, float s) {
  float ln = CUM[k + 1] - CUM[k];
  return ln > 0.0 ? clamp((s - CUM[k]) / ln, 0.0, 1.0) : 0.0;
}
int advance(int k, float s) {  // searchsorted(cum, s, right=True) - 1, clamped to [0, 12], from k on
  while (k < 12 && CUM[k + 1] <= s) k++;
  return k;
}
// local distance between arc lengths s0 <= s1 in segments k0 <= k1 (no cancellation)
float deltaT(int k0, float l0, int k1, float l1) {
  if (k0 == k1) {
    float ua = WA[k0], ub = WB[k0];
    float D0 = l0 * ua + (1.0 - l0) * ub, D1 = l1 * ua + (1.0 - l1) * ub;
    return (T[k0 + 1] - T[k0]) * (ua * ub * (l1 - l0) / (D0 * D1));
  }
  float ua = WA[k0], ub = WB[k0];
  float D0 = l0 * ua + (1.0 - l0) * ub;
  float d = (T[k0 + 1] - T[k0]) * ((1.0 - l0) * ub / D0);
  for (int j = k0 + 1; j < k1; j++) d += T[j + 1] - T[j];
  return d + (T[k1 + 1] - T[k1]) * muOf(k1, l1);
}

void main() {
  vec3 pc = pixelCam();
  float nrm = length(pc);
  vec3 d = normalize(uR * pc);               // unit direction, world = local (no rotation)
  vec3 o = uOrigin;
  // rule 1: clip to the owned prism (closed box; z unbounded)
  float tn = -BIG, tf = BIG;
  for (int a = 0; a < 2; a++) {
    float lo = uBox[2 * a], hi = uBox[2 * a + 1];
    if (d[a] == 0.0) {
      if (o[a] < lo || o[a] > hi) discard;
    } else {
      float t1 = (lo - o[a]) / d[a], t2 = (hi - o[a]) / d[a];
      tn = max(tn, min(t1, t2)); tf = min(tf, max(t1, t2));
    }
  }
  float t0 = max(tn, uNear * nrm * uScale);
  float t1 = min(tf, uTFar);
  // rule 7b: a ray going down through the floor inside its rectangle ends there
  bool onFloor = false;
  vec2 floorXY = vec2(0.0);
  if (uHasFloor && d.z < 0.0 && o.z > uFloorZ) {
    float tfl = (uFloorZ - o.z) / d.z;
    vec2 q = o.xy + tfl * d.xy;
    if (q.x >= uFloorRect.x && q.x <= uFloorRect.y && q.y >= uFloorRect.z && q.y <= uFloorRect.w
        && tfl > t0 && tfl < t1) {
      t1 = tfl; onFloor = true; floorXY = q;
    }
  }
  if (!(t1 > t0)) discard;

  // rule 2: breakpoints t0, 12 candidates, t1
  float cand[12];
  int n = 0;
  for (int j = 0; j < 3; j++) {
    for (int s = 0; s < 2; s++) {
      float sv = s == 0 ? -1.0 : 1.0;
      cand[n++] = d[j] != 0.0 ? (sv - o[j]) / d[j] : t1;
    }
  }
  for (int p = 0; p < 3; p++) {
    int i = p == 2 ? 1 : 0;
    int j = p == 0 ? 1 : 2;
    float den1 = d[i] - d[j], den2 = d[i] + d[j];
    cand[n++] = den1 != 0.0 ? (o[j] - o[i]) / den1 : t1;
    cand[n++] = den2 != 0.0 ? -(o[i] + o[j]) / den2 : t1;
  }
  for (int a = 0; a < 12; a++) cand[a] = clamp(cand[a], t0, t1);
  // optimal 12-input sorting network (39 compare-exchanges, constant indices: registers, no loops)
  CX(0, 8) CX(1, 7) CX(2, 6) CX(3, 11) CX(4, 10) CX(5, 9)
  CX(0, 1) CX(2, 5) CX(3, 4) CX(6, 9) CX(7, 8) CX(10, 11)
  CX(0, 2) CX(1, 6) CX(5, 10) CX(9, 11)
  CX(0, 3) CX(1, 2) CX(4, 6) CX(5, 7) CX(8, 11) CX(9, 10)
  CX(1, 4) CX(3, 5) CX(6, 8) CX(7, 10)
  CX(1, 3) CX(2, 5) CX(6, 9) CX(8, 10)
  CX(2, 3) CX(4, 5) CX(6, 7) CX(8, 9)
  CX(4, 6) CX(5, 7)
  CX(3, 4) CX(5, 6) CX(7, 8)
  T[0] = t0; T[13] = t1;
  for (int a = 0; a < 12; a++) T[a + 1] = cand[a];
  CUM[0] = 0.0;
  for (int k = 0; k < 13; k++) {
    float ta = T[k], tb = T[k + 1];
    if (!(tb > ta)) {
      // zero length (most candidates clamp to t0 or t1): never holds a sample midpoint
      WA[k] = 1.0; WB[k] = 1.0; CA[k] = vec3(0.0); CB[k] = vec3(0.0);
      CUM[k + 1] = CUM[k];
      continue;
    }
    vec3 xm = o + (0.5 * (ta + tb)) * d;
    vec3 ax = abs(xm);
    int kk = 0;
    if (ax.y > ax[kk]) kk = 1;
    if (ax.z > ax[kk]) kk = 2;
    bool outside = ax[kk] > 1.0;
    float sg = sign(xm[kk]);
    if (sg == 0.0) sg = 1.0;
    float wa, wb;
    CA[k] = contractIn(o + ta * d, outside, kk, sg, wa);
    CB[k] = contractIn(o + tb * d, outside, kk, sg, wb);
    WA[k] = wa; WB[k] = wb;
    CUM[k + 1] = CUM[k] + length(CB[k] - CA[k]);
  }

  // rules 3-7: the lattice i * delta from the block entry
  float L = CUM[13];
  int ns = min(int(ceil(L / uStep)), uMaxSamples);
  vec3 C = vec3(0.0);
  vec4 F = vec4(0.0);
  float tauSum = 0.0;
  int k0 = 0, km = 0, k1 = 0;
  for (int i = 0; i < ns; i++) {
    float s0 = float(i) * uStep;
    if (!(s0 < L)) break;
    float s1 = min(s0 + uStep, L);
    float sm = 0.5 * (s0 + s1);
    km = advance(km, sm);
    float lm = lamOf(km, sm);
    vec3 ct = CA[km] + lm * (CB[km] - CA[km]);     // training frame
    vec3 p = vec3(-ct.x, ct.z, ct.y);               // asset frame: M @ training
    vec3 cellLo; float cellSize;
    int el = emptyLevel(p, cellLo, cellSize);
    if (el > 0) {
      // jump to the last lattice midpoint inside the empty cell's exit along this segment
      float ln = CUM[km + 1] - CUM[km];
      if (ln > 0.0) {
        vec3 ut = (CB[km] - CA[km]) / ln;
        vec3 u = vec3(-ut.x, ut.z, ut.y);
        float ex = BIG;
        for (int a = 0; a < 3; a++) {
          if (u[a] > 0.0) ex = min(ex, (cellLo[a] + cellSize - p[a]) / u[a]);
          else if (u[a] < 0.0) ex = min(ex, (cellLo[a] - p[a]) / u[a]);
        }
        float sExit = min(sm + ex, CUM[km + 1]);
        int inext = int(floor(sExit / uStep - 0.5)) - 1;
        if (inext > i) i = inext - 1;   // the loop's i++ lands on inext; it is checked again
      }
      continue;
    }
    vec3 a3 = vec3(0.0);
    if (uHasGrid) {
      a3 = atlasCoord(p);
      if (a3.x < 0.0) continue;                     // empty sparse block: masked
    }
    // density first
    vec4 gq = uHasGrid ? atlasFetch(uAtlasRGBD, a3) : vec4(0.0);
    float pre = uHasGrid ? denorm(gq.a, uRangeDensity) : 0.0;
    vec4 q0 = vec4(0.0), q1 = vec4(0.0), q2 = vec4(0.0);
    if (uHasPlanes) {
      q0 = planeFetch(uPlaneRGBD, p.yz, 0);
      q1 = planeFetch(uPlaneRGBD, p.xz, 1);
      q2 = planeFetch(uPlaneRGBD, p.xy, 2);
      pre += denorm(q0.a, uRangeDensity) + denorm(q1.a, uRangeDensity) + denorm(q2.a, uRangeDensity);
    }
    k0 = advance(k0, s0);
    k1 = advance(k1, s1);
    float dt = max(deltaT(k0, lamOf(k0, s0), k1, lamOf(k1, s1)), 0.0);
    float sigma = exp(min(clamp(pre, uDensityClamp.x, uDensityClamp.y), 80.0) - 1.0);
    float tau = sigma * dt;
    float alpha = tau < 1e-3 ? tau * (1.0 - tau * (0.5 - tau / 6.0)) : 1.0 - exp(-tau);
    if (!(alpha > uAlphaSkip)) continue;
    float vis = exp(-tauSum);
    if (!(vis > uVisStop)) break;
    vec3 rgbPre = vec3(0.0);
    vec4 fPre = vec4(0.0);
    if (uHasGrid) {
      rgbPre = denorm3(gq.rgb, uRangeFeatures);
      fPre = denorm4(atlasFetch(uAtlasFeat, a3), uRangeFeatures);
    }
    if (uHasPlanes) {
      rgbPre += denorm3(q0.rgb, uRangeFeatures) + denorm3(q1.rgb, uRangeFeatures) + denorm3(q2.rgb, uRangeFeatures);
      fPre += denorm4(planeFetch(uPlaneFeat, p.yz, 0), uRangeFeatures)
            + denorm4(planeFetch(uPlaneFeat, p.xz, 1), uRangeFeatures)
            + denorm4(planeFetch(uPlaneFeat, p.xy, 2), uRangeFeatures);
    }
    float w = vis * alpha;
    C += w * (1.0 / (1.0 + exp(-rgbPre)));
    F += w * (1.0 / (1.0 + exp(-fPre)));
    tauSum += tau;
  }
  float a = 1.0 - exp(-tauSum);
  if (onFloor) {
    float rest = exp(-tauSum);
    vec2 fsz = vec2(textureSize(uFloorRGB, 0));
    vec2 ft = (floorXY - uFloorRect.xz) / (uFloorRect.yw - uFloorRect.xz) * fsz - 0.5;
    C += rest * floorFetch(uFloorRGB, ft).rgb;
    F += rest * floorFetch(uFloorFeat, ft);
    a = 1.0;
  }
  if (uTint.w > 0.0) C = mix(C, uTint.rgb * a, uTint.w);
  outColor = vec4(C, a);
  outFeat = vec4(F.xyz, a);
  outFeat2 = vec4(F.w, 0.0, 0.0, a);
  if (uDominance) {
    vec4 prev = texelFetch(uDomPrev, ivec2(gl_FragCoord.xy), 0);
    float w = (1.0 - prev.z) * a;                 // blend weight prod_{j<k}(1 - a_j) a_k
    outDom = w > prev.x ? vec4(w, uDrawIndex, prev.z + w, 0.0) : vec4(prev.xy, prev.z + w, 0.0);
  } else {
    outDom = vec4(0.0);
  }
}`;
}

/**
 * Final pass (rules 9-10): composite the background, run the deferred MLP once per pixel.
 * `dims` = [34, h1, ..., 3] (null: no MLP). All MLPs live in one RGBA32F texture uW: MLP m,
 * layer l, input row i is texel row m * uRowsPerMLP + off_l + i (row off_l + in_l: the bias),
 * column o holds outputs 4o..4o+3. With uPerBlock the MLP index is the dominant block's draw
 * index from the dominance target, else 0 (the shared MLP).
 */
export function finalFragmentShader(dims) {
  const L = dims ? dims.length - 1 : 0;
  let body = '';
  if (L > 0) {
    let off = 0;
    body += `  int m = uPerBlock ? int(texelFetch(uDom, px, 0).y + 0.5) : 0;\n`;
    body += `  int base = m * uRowsPerMLP;\n`;
    body += `  float h0[${dims[0]}];\n`;
    body += `  for (int i = 0; i < ${dims[0]}; i++) h0[i] = abs(x[i]) < uInputZero ? 0.0 : x[i];\n`;
    for (let l = 0; l < L; l++) {
      const nin = dims[l], nout = dims[l + 1], o4 = Math.ceil(nout / 4);
      const last = l === L - 1;
      body += `  float h${l + 1}[${o4 * 4}];\n`;
      body += `  for (int o = 0; o < ${o4}; o++) {\n`;
      body += `    vec4 acc = texelFetch(uW, ivec2(o, base + ${off + nin}), 0);\n`;
      body += `    for (int i = 0; i < ${nin}; i++) acc += h${l}[i] * texelFetch(uW, ivec2(o, base + ${off} + i), 0);\n`;
      body += last ? `    acc = 1.0 / (1.0 + exp(-acc));\n` : `    acc = max(acc, 0.0);\n`;
      body += `    h${l + 1}[4 * o] = acc.x; h${l + 1}[4 * o + 1] = acc.y; h${l + 1}[4 * o + 2] = acc.z; h${l + 1}[4 * o + 3] = acc.w;\n`;
      body += `  }\n`;
      off += nin + 1;
    }
    body += `  if (uHasMLP) rgb += vec3(h${L}[0], h${L}[1], h${L}[2]);\n`;
  }
  return `#version 300 es
precision highp float;
precision highp int;
${CAMERA_GLSL}
uniform highp sampler2D uAccum0;  // C, A
uniform highp sampler2D uAccum1;  // F.xyz
uniform highp sampler2D uAccum2;  // F.w
uniform highp sampler2D uDom;     // best w, best draw index, A
uniform highp sampler2D uW;       // MLP weights
uniform int uRowsPerMLP;
uniform bool uPerBlock;
uniform bool uHasMLP;
uniform vec3 uBackground;
uniform float uInputZero;
uniform bool uShowAlpha;
out vec4 outColor;
void main() {
  ivec2 px = ivec2(gl_FragCoord.xy);
  vec4 a0 = texelFetch(uAccum0, px, 0);
  vec3 f3 = texelFetch(uAccum1, px, 0).xyz;
  float f4 = texelFetch(uAccum2, px, 0).x;
  float V = 1.0 - a0.a;
  vec3 diffuse = a0.rgb + V * uBackground;
  vec3 dir = normalize(uR * pixelCam());
  vec3 rgb = diffuse;
  float x[34];
  x[0] = diffuse.r; x[1] = diffuse.g; x[2] = diffuse.b;
  x[3] = f3.x; x[4] = f3.y; x[5] = f3.z; x[6] = f4;
  x[7] = dir.x; x[8] = dir.y; x[9] = dir.z;
  for (int k = 0; k < 4; k++) {
    float sc = exp2(float(k));
    for (int c = 0; c < 3; c++) {
      x[10 + 3 * k + c] = sin(sc * dir[c]);
      x[22 + 3 * k + c] = sin(sc * dir[c] + 1.5707963267948966);
    }
  }
${body}
  outColor = uShowAlpha ? vec4(vec3(a0.a), 1.0) : vec4(rgb, 1.0);
}`;
}

// Present a float texture on the canvas (clamped by the 8-bit target).
export const BLIT_FS = `#version 300 es
precision highp float;
uniform highp sampler2D uTex;
out vec4 outColor;
void main() { outColor = vec4(clamp(texelFetch(uTex, ivec2(gl_FragCoord.xy), 0).rgb, 0.0, 1.0), 1.0); }`;
