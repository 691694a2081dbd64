// Batched matmul: c[b] = act(alpha * op(a[b]) op(b[b]) + bias), op = optional transpose.
// Storage is `elem` (f32 or f16), accumulation is f32. Shapes and batch strides come in the
// uniform; transposes, bias, activation, vec4 eligibility and block sizes are override constants.
//
// Two kernels share the bindings:
// - `mm_reg`: no workgroup memory; each invocation keeps a (4 RQ) x (4 CQ) block in registers and
//   reads 4x4 sub-blocks of a and b per K step (for CPU Vulkan, where barriers are slow);
// - `mm_tiled`: 64x64 output tile per workgroup staged through workgroup memory, 4x4 per thread.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    batch: u32,
    tiles_n: u32,
    tiles_m: u32,
    batch_rank: u32,
    _pad0: u32,
    alpha: f32,
    act_alpha: f32,
    act_beta: f32,
    _pad1: u32,
    // Output batch dims and a/b batch strides in elements (0 on broadcast dims), four per vec4.
    out_batch: array<vec4<u32>, 2>,
    a_bstride: array<vec4<u32>, 2>,
    b_bstride: array<vec4<u32>, 2>,
}

@group(0) @binding(0) var<uniform> p: Params;
// Inputs are read through vec4 views: aligned quads load in one access, and any single element is
// `x[o >> 2][o & 3]` (buffers are padded to 16 bytes, so the last quad is always in bounds).
@group(0) @binding(1) var<storage, read> a4: array<elem4>;
@group(0) @binding(2) var<storage, read> b4: array<elem4>;
// Without a bias the op binds `a` here again; HAS_BIAS = false never reads it.
@group(0) @binding(3) var<storage, read> bias: array<elem>;
@group(0) @binding(4) var<storage, read_write> c: array<elem>;

override TRANS_A: bool = false;
override TRANS_B: bool = false;
override HAS_BIAS: bool = false;
override ACT: u32 = 0u;
// The operand's contiguous axis is a multiple of 4 (a: K, or M when transposed; b: N, or K when
// transposed), so its quads are aligned and can be loaded as one vec4.
override A_VEC: bool = false;
override B_VEC: bool = false;
// mm_reg: workgroup size, invocations across column blocks, row quads and column quads per
// invocation (RQ * CQ <= 8).
override WG: u32 = 64u;
override WG_X: u32 = 1u;
override RQ: u32 = 2u;
override CQ: u32 = 2u;

// ---- activation epilogue: the formulas of elementwise.wgsl ----

fn erf_approx(x: f32) -> f32 {
    let s = sign(x);
    let a = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * a);
    let y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t * exp(-a * a);
    return s * y;
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

fn activate(x: f32) -> f32 {
    switch ACT {
        case 1u: { return x * sigmoid(x); }
        case 2u: { return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752)); }
        case 3u: {
            let inner = 0.79788456080286536 * (x + 0.044715 * x * x * x);
            let cl = clamp(inner, -15.0, 15.0);
            let e = exp(2.0 * cl);
            return 0.5 * x * (1.0 + (e - 1.0) / (e + 1.0));
        }
        case 4u: { return x * sigmoid(1.702 * x); }
        case 5u: { return p.act_alpha * x + p.act_beta; }
        case 6u: { return max(x, 0.0); }
        case 7u: { return sigmoid(x); }
        default: { return x; }
    }
}

// ---- indexing ----

fn dim_at(v: array<vec4<u32>, 2>, i: u32) -> u32 {
    return v[i / 4u][i % 4u];
}

// Element offsets of batch `bi`'s a and b matrices.
fn batch_offsets(bi: u32) -> vec2<u32> {
    var rem = bi;
    var off = vec2<u32>(0u, 0u);
    for (var d = i32(p.batch_rank) - 1; d >= 0; d--) {
        let size = dim_at(p.out_batch, u32(d));
        let idx = rem % size;
        rem = rem / size;
        off += idx * vec2<u32>(dim_at(p.a_bstride, u32(d)), dim_at(p.b_bstride, u32(d)));
    }
    return off;
}

fn a_at(o: u32) -> f32 {
    return f32(a4[o >> 2u][o & 3u]);
}

fn b_at(o: u32) -> f32 {
    return f32(b4[o >> 2u][o & 3u]);
}

// a[i, kk] of the (untransposed) operand, 0 outside the matrix.
fn a_elem(base: u32, i: u32, kk: u32) -> f32 {
    if (i >= p.m || kk >= p.k) { return 0.0; }
    if (TRANS_A) { return a_at(base + kk * p.m + i); }
    return a_at(base + i * p.k + kk);
}

// b[kk, j] of the (untransposed) operand, 0 outside the matrix.
fn b_elem(base: u32, kk: u32, j: u32) -> f32 {
    if (kk >= p.k || j >= p.n) { return 0.0; }
    if (TRANS_B) { return b_at(base + j * p.k + kk); }
    return b_at(base + kk * p.n + j);
}

// Rows i0..i0+3, columns k..k+3 of a: column r of the result is row i0 + r.
// `fast`: aligned vec4 loads (rows past M are clamped: their results are never stored).
fn a_quad(base: u32, i0: u32, k: u32, fast: bool) -> mat4x4<f32> {
    if (fast && !TRANS_A) {
        let last = p.m - 1u;
        return mat4x4<f32>(
            vec4<f32>(a4[(base + min(i0, last) * p.k + k) >> 2u]),
            vec4<f32>(a4[(base + min(i0 + 1u, last) * p.k + k) >> 2u]),
            vec4<f32>(a4[(base + min(i0 + 2u, last) * p.k + k) >> 2u]),
            vec4<f32>(a4[(base + min(i0 + 3u, last) * p.k + k) >> 2u]));
    }
    if (fast && TRANS_A) {
        let col = base + min(i0, p.m - 4u);
        return transpose(mat4x4<f32>(
            vec4<f32>(a4[(col + k * p.m) >> 2u]),
            vec4<f32>(a4[(col + (k + 1u) * p.m) >> 2u]),
            vec4<f32>(a4[(col + (k + 2u) * p.m) >> 2u]),
            vec4<f32>(a4[(col + (k + 3u) * p.m) >> 2u])));
    }
    var q: mat4x4<f32>;
    for (var r = 0u; r < 4u; r++) {
        q[r] = vec4<f32>(a_elem(base, i0 + r, k), a_elem(base, i0 + r, k + 1u),
                         a_elem(base, i0 + r, k + 2u), a_elem(base, i0 + r, k + 3u));
    }
    return q;
}

// Rows k..k+3, columns j0..j0+3 of b: column s of the result is row k + s.
fn b_quad(base: u32, k: u32, j0: u32, fast: bool) -> mat4x4<f32> {
    if (fast && !TRANS_B) {
        let col = base + min(j0, p.n - 4u);
        return mat4x4<f32>(
            vec4<f32>(b4[(col + k * p.n) >> 2u]),
            vec4<f32>(b4[(col + (k + 1u) * p.n) >> 2u]),
            vec4<f32>(b4[(col + (k + 2u) * p.n) >> 2u]),
            vec4<f32>(b4[(col + (k + 3u) * p.n) >> 2u]));
    }
    if (fast && TRANS_B) {
        let last = p.n - 1u;
        return transpose(mat4x4<f32>(
            vec4<f32>(b4[(base + min(j0, last) * p.k + k) >> 2u]),
            vec4<f32>(b4[(base + min(j0 + 1u, last) * p.k + k) >> 2u]),
            vec4<f32>(b4[(base + min(j0 + 2u, last) * p.k + k) >> 2u]),
            vec4<f32>(b4[(base + min(j0 + 3u, last) * p.k + k) >> 2u])));
    }
    var q: mat4x4<f32>;
    for (var s = 0u; s < 4u; s++) {
        q[s] = vec4<f32>(b_elem(base, k + s, j0), b_elem(base, k + s, j0 + 1u),
                         b_elem(base, k + s, j0 + 2u), b_elem(base, k + s, j0 + 3u));
    }
    return q;
}

// Epilogue for one output element (caller checks i < M, j < N).
fn store(cbase: u32, i: u32, j: u32, acc: f32) {
    var v = p.alpha * acc;
    if (HAS_BIAS) { v += f32(bias[j]); }
    c[cbase + i * p.n + j] = elem(activate(v));
}

fn linear_wg(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
}

// ---- register-blocked kernel ----

const MAX_ACC: u32 = 32u; // (4 RQ) * CQ accumulators of vec4

// acc[(4 rq + r) CQ + q] += a[i0 + 4 rq + r, k..k+3] . b[k..k+3, j0 + 4 q..]
fn reg_step(acc: ptr<function, array<vec4<f32>, MAX_ACC>>, off: vec2<u32>, i0: u32, j0: u32,
            k: u32, a_fast: bool, b_fast: bool) {
    var bq: array<mat4x4<f32>, 4>;
    for (var q = 0u; q < CQ; q++) {
        bq[q] = b_quad(off.y, k, j0 + 4u * q, b_fast);
    }
    for (var rq = 0u; rq < RQ; rq++) {
        let aq = a_quad(off.x, i0 + 4u * rq, k, a_fast);
        for (var r = 0u; r < 4u; r++) {
            for (var q = 0u; q < CQ; q++) {
                let x = (rq * 4u + r) * CQ + q;
                (*acc)[x] += bq[q] * aq[r];
            }
        }
    }
}

@compute @workgroup_size(WG)
fn mm_reg(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let t = linear_wg(wg, nwg);
    let tiles = p.tiles_n * p.tiles_m;
    if (t >= tiles * p.batch) { return; }
    let bi = t / tiles;
    let tn = t % tiles % p.tiles_n;
    let tm = t % tiles / p.tiles_n;
    // Column blocks come from the workgroup id alone when WG_X = 1, so b's loads are uniform
    // across the invocations that CPU Vulkan runs as SIMD lanes.
    let lx = lid % WG_X;
    let ly = lid / WG_X;
    let j0 = (tn * WG_X + lx) * CQ * 4u;
    let i0 = (tm * (WG / WG_X) + ly) * RQ * 4u;
    if (i0 >= p.m || j0 >= p.n) { return; }
    let off = batch_offsets(bi);

    var acc: array<vec4<f32>, MAX_ACC>;
    // Whole K quads take the operands' vec4 paths; a ragged last quad reads guarded elements.
    let k_full = p.k & ~3u;
    for (var k = 0u; k < k_full; k += 4u) {
        reg_step(&acc, off, i0, j0, k, A_VEC, B_VEC);
    }
    if (k_full < p.k) {
        reg_step(&acc, off, i0, j0, k_full, false, false);
    }

    let cbase = bi * p.m * p.n;
    for (var rq = 0u; rq < RQ; rq++) {
        for (var r = 0u; r < 4u; r++) {
            let i = i0 + rq * 4u + r;
            if (i >= p.m) { continue; }
            for (var q = 0u; q < CQ; q++) {
                let v = acc[(rq * 4u + r) * CQ + q];
                for (var s = 0u; s < 4u; s++) {
                    let j = j0 + 4u * q + s;
                    if (j < p.n) { store(cbase, i, j, v[s]); }
                }
            }
        }
    }
}

// ---- workgroup-memory tiled kernel ----

const TM: u32 = 64u;
const TN: u32 = 64u;
const TK: u32 = 16u;
const TPB: u32 = 256u; // threads: 16 x 16, each 4 x 4 outputs

var<workgroup> ta: array<f32, 1024>; // [TK][TM]
var<workgroup> tb: array<f32, 1024>; // [TK][TN]

@compute @workgroup_size(256)
fn mm_tiled(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    // Uniform per workgroup, so the early return keeps the barriers in uniform control flow.
    let t = linear_wg(wg, nwg);
    let tiles = p.tiles_n * p.tiles_m;
    if (t >= tiles * p.batch) { return; }
    let bi = t / tiles;
    let n0 = (t % tiles % p.tiles_n) * TN;
    let m0 = (t % tiles / p.tiles_n) * TM;
    let off = batch_offsets(bi);
    let tx = lid % 16u;
    let ty = lid / 16u;

    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += TK) {
        // Consecutive threads walk the operand's contiguous axis, so global reads coalesce.
        for (var e = lid; e < TK * TM; e += TPB) {
            var i: u32;
            var kk: u32;
            if (TRANS_A) { i = e % TM; kk = e / TM; } else { kk = e % TK; i = e / TK; }
            ta[kk * TM + i] = a_elem(off.x, m0 + i, k0 + kk);
        }
        for (var e = lid; e < TK * TN; e += TPB) {
            var j: u32;
            var kk: u32;
            if (TRANS_B) { kk = e % TK; j = e / TK; } else { j = e % TN; kk = e / TN; }
            tb[kk * TN + j] = b_elem(off.y, k0 + kk, n0 + j);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let bv = vec4<f32>(tb[kk * TN + tx * 4u], tb[kk * TN + tx * 4u + 1u],
                               tb[kk * TN + tx * 4u + 2u], tb[kk * TN + tx * 4u + 3u]);
            for (var r = 0u; r < 4u; r++) {
                acc[r] += ta[kk * TM + ty * 4u + r] * bv;
            }
        }
        workgroupBarrier();
    }

    let cbase = bi * p.m * p.n;
    for (var r = 0u; r < 4u; r++) {
        let i = m0 + ty * 4u + r;
        if (i >= p.m) { continue; }
        for (var s = 0u; s < 4u; s++) {
            let j = n0 + tx * 4u + s;
            if (j < p.n) { store(cbase, i, j, acc[r][s]); }
        }
    }
}
