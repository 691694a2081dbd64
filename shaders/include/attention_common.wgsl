// Shared by attention.wgsl and attention_sg.wgsl: the uniform, the bindings, the override
// constants both read, the strided loads and the online-softmax state of one query row.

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

const MAX_D4: u32 = 32u;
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
