// Fused attention with online softmax: one pass over the keys keeps a running max `m`, running
// sum `l` and an f32 accumulator per query row, so the [Tq, Tk] score matrix never exists.
//
// Every tensor is a strided view (element offset + strides for batch1, batch2, head, token, dim)
// so transformer, ADM channel-first qkv and temporal clip layouts need no copies. Storage is read
// through `elem4` arrays: contiguous, 4-aligned head rows load as one vector (VEC), anything else
// picks the scalar out of its vector. Keys are visited as [prefix keys ; self keys], four at a
// time, so the accumulator is rescaled once per four keys rather than once per key.

struct Lay {
    off: u32,
    b1: u32,
    b2: u32,
    head: u32,
    tok: u32,
    dim: u32,
    pad0: u32,
    pad1: u32,
}

struct Params {
    n_b1: u32,
    n_b2: u32,
    heads: u32,
    tq: u32,
    tk: u32,
    d: u32,
    plen: u32, // prefix keys per batch1 (0 without a prefix)
    scale: f32,
    rows: u32, // n_b1 * n_b2 * heads * tq
    pad0: u32,
    pad1: u32,
    pad2: u32,
    q: Lay,
    k: Lay,
    v: Lay,
    o: Lay,
    pk: Lay,
    pv: Lay,
}

@group(0) @binding(0) var<uniform> p: Params;
// Unused optional inputs are bound to q so that every entry point has one fixed layout.
@group(0) @binding(1) var<storage, read> q4: array<elem4>;
@group(0) @binding(2) var<storage, read> k4: array<elem4>;
@group(0) @binding(3) var<storage, read> v4: array<elem4>;
@group(0) @binding(4) var<storage, read> bias: array<elem>; // [heads, tq, tk]
@group(0) @binding(5) var<storage, read> pk4: array<elem4>;
@group(0) @binding(6) var<storage, read> pv4: array<elem4>;
@group(0) @binding(7) var<storage, read> pmask: array<elem>; // [n_b1, plen], 0 = drop
@group(0) @binding(8) var<storage, read_write> out: array<elem>;

override WG: u32 = 64u;
// Head dim in vec4s; loops run to D4 so the compiler can unroll them and keep the
// accumulators in registers. MAX_D4 (D <= 128) only bounds the private arrays.
override D4: u32 = 16u;
// All q/k/v (and prefix) head rows are contiguous and 4-aligned: load them as vectors.
override VEC: bool = false;
override CAUSAL: bool = false;
override HAS_BIAS: bool = false;
override HAS_PREFIX: bool = false;
override HAS_MASK: bool = false;
// Keys per shared tile in `tiled` (a multiple of 4, BK * D4 <= TILE4).
override BK: u32 = 32u;

const MAX_D4: u32 = 32u;
const TILE4: u32 = 512u; // 2 tiles x 512 x vec4<f32> = 16 KiB of workgroup memory
const NEG: f32 = -3.0e38; // below any real logit; exp(NEG - m) underflows to 0

const SRC_Q: u32 = 0u;
const SRC_K: u32 = 1u;
const SRC_V: u32 = 2u;
const SRC_PK: u32 = 3u;
const SRC_PV: u32 = 4u;

var<private> qv: array<vec4<f32>, MAX_D4>;
var<private> acc: array<vec4<f32>, MAX_D4>;
var<private> m_run: f32;
var<private> l_run: f32;

var<workgroup> tile_k: array<vec4<f32>, TILE4>;
var<workgroup> tile_v: array<vec4<f32>, TILE4>;

fn fetch4(src: u32, i: u32) -> vec4<f32> {
    switch src {
        case 0u: { return vec4<f32>(q4[i]); }
        case 1u: { return vec4<f32>(k4[i]); }
        case 2u: { return vec4<f32>(v4[i]); }
        case 3u: { return vec4<f32>(pk4[i]); }
        default: { return vec4<f32>(pv4[i]); }
    }
}

fn fetch1(src: u32, e: u32) -> f32 {
    return fetch4(src, e >> 2u)[e & 3u];
}

// Dims 4i..4i+3 of the head row starting at element `base` with dim stride `sd`; dims past D
// read as 0 so they add nothing to dot products and are never stored.
fn row4(src: u32, base: u32, sd: u32, i: u32) -> vec4<f32> {
    if (VEC) {
        return fetch4(src, (base >> 2u) + i);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        let d = i * 4u + c;
        if (d < p.d) {
            r[c] = fetch1(src, base + d * sd);
        }
    }
    return r;
}

fn lay_base(l: Lay, b1: u32, b2: u32, h: u32, t: u32) -> u32 {
    return l.off + b1 * l.b1 + b2 * l.b2 + h * l.head + t * l.tok;
}

struct Row {
    b1: u32,
    b2: u32,
    h: u32,
    t: u32,
}

// Rows are numbered (b1, head, token, b2) with b2 fastest: in the temporal layout b2 is the
// pixel, so neighbouring invocations read neighbouring addresses.
fn row_of(r: u32) -> Row {
    let b2 = r % p.n_b2;
    let rest = r / p.n_b2;
    let t = rest % p.tq;
    let rest2 = rest / p.tq;
    return Row(rest2 / p.heads, b2, rest2 % p.heads, t);
}

fn begin_row(row: Row) {
    let base = lay_base(p.q, row.b1, row.b2, row.h, row.t);
    for (var i = 0u; i < D4; i++) {
        qv[i] = row4(SRC_Q, base, p.q.dim, i);
        acc[i] = vec4<f32>(0.0);
    }
    m_run = NEG;
    l_run = 0.0;
}

// Folds four logits into the running state; returns their softmax weights relative to the new
// running max (0 for invalid keys) after rescaling the accumulator.
fn softmax_step(s_in: vec4<f32>, valid: vec4<bool>) -> vec4<f32> {
    let s = select(vec4<f32>(NEG), s_in, valid);
    let m_new = max(m_run, max(max(s.x, s.y), max(s.z, s.w)));
    let corr = exp(m_run - m_new);
    let w = select(vec4<f32>(0.0), exp(s - m_new), valid);
    l_run = l_run * corr + (w.x + w.y + w.z + w.w);
    m_run = m_new;
    for (var i = 0u; i < D4; i++) {
        acc[i] *= corr;
    }
    return w;
}

// Additive terms of self keys j (bias) and whether they exist and pass the causal mask.
fn self_extra(row: Row, j: vec4<u32>) -> vec4<f32> {
    var e = vec4<f32>(0.0);
    if (HAS_BIAS) {
        let base = (row.h * p.tq + row.t) * p.tk;
        for (var c = 0u; c < 4u; c++) {
            if (j[c] < p.tk) {
                e[c] = f32(bias[base + j[c]]);
            }
        }
    }
    return e;
}

fn self_valid(row: Row, j: vec4<u32>) -> vec4<bool> {
    var ok = j < vec4<u32>(p.tk);
    if (CAUSAL) {
        ok = ok & (j <= vec4<u32>(row.t));
    }
    return ok;
}

fn prefix_valid(row: Row, j: vec4<u32>) -> vec4<bool> {
    var ok = j < vec4<u32>(p.plen);
    if (HAS_MASK) {
        for (var c = 0u; c < 4u; c++) {
            if (ok[c]) {
                ok[c] = f32(pmask[row.b1 * p.plen + j[c]]) != 0.0;
            }
        }
    }
    return ok;
}

// Self keys a query may see: all of them, or 0..=t under the causal mask.
fn self_end(t: u32) -> u32 {
    if (CAUSAL) {
        return min(p.tk, t + 1u);
    }
    return p.tk;
}

fn finish_row(row: Row) {
    let inv = select(0.0, 1.0 / l_run, l_run > 0.0);
    let base = lay_base(p.o, row.b1, row.b2, row.h, row.t);
    for (var i = 0u; i < D4; i++) {
        let a = acc[i] * inv;
        for (var c = 0u; c < 4u; c++) {
            let d = i * 4u + c;
            if (d < p.d) {
                out[base + d * p.o.dim] = elem(a[c]);
            }
        }
    }
}

// ---- rows: one query row per invocation, K/V straight from storage (lavapipe) ----

// Keys j (clamped to key 0 when invalid, so every load stays inside the tensor).
fn attend_global(ksrc: u32, vsrc: u32, kl: Lay, vl: Lay, row: Row, j: vec4<u32>, valid: vec4<bool>,
                 extra: vec4<f32>) {
    let jj = select(vec4<u32>(0u), j, valid);
    let kb = vec4<u32>(lay_base(kl, row.b1, row.b2, row.h, jj.x), lay_base(kl, row.b1, row.b2, row.h, jj.y),
                       lay_base(kl, row.b1, row.b2, row.h, jj.z), lay_base(kl, row.b1, row.b2, row.h, jj.w));
    var s = vec4<f32>(0.0);
    for (var i = 0u; i < D4; i++) {
        let qi = qv[i];
        s += vec4<f32>(dot(qi, row4(ksrc, kb.x, kl.dim, i)), dot(qi, row4(ksrc, kb.y, kl.dim, i)),
                       dot(qi, row4(ksrc, kb.z, kl.dim, i)), dot(qi, row4(ksrc, kb.w, kl.dim, i)));
    }
    let w = softmax_step(s * p.scale + extra, valid);
    let vb = vec4<u32>(lay_base(vl, row.b1, row.b2, row.h, jj.x), lay_base(vl, row.b1, row.b2, row.h, jj.y),
                       lay_base(vl, row.b1, row.b2, row.h, jj.z), lay_base(vl, row.b1, row.b2, row.h, jj.w));
    for (var i = 0u; i < D4; i++) {
        acc[i] += w.x * row4(vsrc, vb.x, vl.dim, i) + w.y * row4(vsrc, vb.y, vl.dim, i)
                + w.z * row4(vsrc, vb.z, vl.dim, i) + w.w * row4(vsrc, vb.w, vl.dim, i);
    }
}

@compute @workgroup_size(WG)
fn rows(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let r = (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
    if (r >= p.rows) { return; }
    let row = row_of(r);
    begin_row(row);
    let lane = vec4<u32>(0u, 1u, 2u, 3u);
    if (HAS_PREFIX) {
        for (var j0 = 0u; j0 < p.plen; j0 += 4u) {
            let j = vec4<u32>(j0) + lane;
            attend_global(SRC_PK, SRC_PV, p.pk, p.pv, row, j, prefix_valid(row, j), vec4<f32>(0.0));
        }
    }
    let end = self_end(row.t);
    for (var j0 = 0u; j0 < end; j0 += 4u) {
        let j = vec4<u32>(j0) + lane;
        attend_global(SRC_K, SRC_V, p.k, p.v, row, j, self_valid(row, j), self_extra(row, j));
    }
    finish_row(row);
}

// ---- tiled: WG query rows of one (batch, head) share K/V tiles in workgroup memory (GPUs) ----

// Stages keys j0..j0+n of one source into the tiles; every invocation takes part.
fn stage_tile(ksrc: u32, vsrc: u32, kl: Lay, vl: Lay, row: Row, j0: u32, n: u32, lid: u32) {
    for (var e = lid; e < n * D4; e += WG) {
        let jl = e / D4;
        let i = e % D4;
        tile_k[e] = row4(ksrc, lay_base(kl, row.b1, row.b2, row.h, j0 + jl), kl.dim, i);
        tile_v[e] = row4(vsrc, lay_base(vl, row.b1, row.b2, row.h, j0 + jl), vl.dim, i);
    }
}

// Keys jl..jl+3 of the staged tile (indices past the staged count are masked by `valid` and
// clamped to the tile's first key).
fn attend_tile(jl: vec4<u32>, valid: vec4<bool>, extra: vec4<f32>) {
    let t = select(vec4<u32>(0u), jl, valid) * D4;
    var s = vec4<f32>(0.0);
    for (var i = 0u; i < D4; i++) {
        let qi = qv[i];
        s += vec4<f32>(dot(qi, tile_k[t.x + i]), dot(qi, tile_k[t.y + i]),
                       dot(qi, tile_k[t.z + i]), dot(qi, tile_k[t.w + i]));
    }
    let w = softmax_step(s * p.scale + extra, valid);
    for (var i = 0u; i < D4; i++) {
        acc[i] += w.x * tile_v[t.x + i] + w.y * tile_v[t.y + i] + w.z * tile_v[t.z + i]
                + w.w * tile_v[t.w + i];
    }
}

@compute @workgroup_size(WG)
fn tiled(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let lin = wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
    let tiles_q = (p.tq + WG - 1u) / WG;
    let groups = p.n_b1 * p.n_b2 * p.heads;
    // Uniform per workgroup, so the barriers below stay in uniform control flow.
    let g = lin / tiles_q;
    if (g >= groups) { return; }
    let t_first = (lin % tiles_q) * WG;
    let t_last = min(p.tq, t_first + WG) - 1u;
    var row = Row(g / (p.n_b2 * p.heads), (g / p.heads) % p.n_b2, g % p.heads, min(t_first + lid, t_last));
    let live = t_first + lid < p.tq;
    begin_row(row);
    let lane = vec4<u32>(0u, 1u, 2u, 3u);
    if (HAS_PREFIX) {
        for (var j0 = 0u; j0 < p.plen; j0 += BK) {
            let n = min(BK, p.plen - j0);
            workgroupBarrier();
            stage_tile(SRC_PK, SRC_PV, p.pk, p.pv, row, j0, n, lid);
            workgroupBarrier();
            for (var jl = 0u; jl < n; jl += 4u) {
                let l = vec4<u32>(jl) + lane;
                let valid = (l < vec4<u32>(n)) & prefix_valid(row, vec4<u32>(j0) + l);
                attend_tile(l, valid, vec4<f32>(0.0));
            }
        }
    }
    // Tiles up to the last row's causal end; each row masks its own keys.
    let end = self_end(t_last);
    for (var j0 = 0u; j0 < end; j0 += BK) {
        let n = min(BK, end - j0);
        workgroupBarrier();
        stage_tile(SRC_K, SRC_V, p.k, p.v, row, j0, n, lid);
        workgroupBarrier();
        let mine = min(n, self_end(row.t) - min(self_end(row.t), j0));
        for (var jl = 0u; jl < mine; jl += 4u) {
            let l = vec4<u32>(jl) + lane;
            let j = vec4<u32>(j0) + l;
            let valid = (l < vec4<u32>(n)) & self_valid(row, j);
            attend_tile(l, valid, self_extra(row, j));
        }
    }
    if (live) {
        finish_row(row);
    }
}
