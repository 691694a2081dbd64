// Batched matmul: c[b] = act(alpha * op(a[b]) op(b[b]) + bias), op = optional transpose.
// Storage is `elem` (f32 or f16), accumulation is f32. Shapes and batch strides come in the
// uniform; transposes, bias, activation, vec4 eligibility and block sizes are override constants.
//
// Three kernels share the bindings (matmul_sg.wgsl has a fourth, for 8-lane subgroups):
// - `mm_v8` / `mm_v8_scalar`: no workgroup memory; a fixed 8x8 block per invocation in named
//   vec4 accumulators, every operand read as vec4 (the fast path for CPU Vulkan when K and the
//   operands' contiguous axes are multiples of 4); stores as vec4 or, for N % 4 != 0, elements;
// - `mm_reg`: no workgroup memory; each invocation keeps a (4 RQ) x (4 CQ) block in registers and
//   reads 4x4 sub-blocks of a and b per K step (any shape; the guarded fallback of `mm_v8`);
// - `mm_tiled`: 64x64 output tile per workgroup staged through workgroup memory, 4x4 per thread.

#include "matmul_common.wgsl"

// mm_v8's view of c (N a multiple of 4), so row quads store in one access. One entry point may
// not use both views, hence `mm_v8_scalar` for other N.
@group(0) @binding(4) var<storage, read_write> c4: array<elem4>;
// The operand's contiguous axis is a multiple of 4 (a: K, or M when transposed; b: N, or K when
// transposed), so its quads are aligned and can be loaded as one vec4.
override A_VEC: bool = false;
override B_VEC: bool = false;
// mm_reg: invocations across column blocks, row quads and column quads per
// invocation (RQ * CQ <= 8).
override WG_X: u32 = 1u;
override RQ: u32 = 2u;
override CQ: u32 = 2u;

// ---- indexing ----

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
    // Whole K quads take the operands' vec4 paths; a ragged last quad reads guarded elements. One
    // loop body for both: a separate tail step would be a second copy of the block's code, and
    // LLVM's compile time on lavapipe grows with it (seconds per variant).
    for (var k = 0u; k < p.k; k += 4u) {
        let whole = k + 4u <= p.k;
        reg_step(&acc, off, i0, j0, k, A_VEC && whole, B_VEC && whole);
    }

    // One row of the block stored per iteration, then the rows below shifted up one: inlined,
    // the (4 RQ) x (4 CQ) guarded stores are each per-lane code for LLVM (seconds per variant on
    // lavapipe), and a private array indexed by the loop counter costs as much again. The trip
    // count depends on the row block, so the loop stays a loop.
    let cbase = bi * p.m * p.n;
    let rows = min(4u * RQ, p.m - i0);
    for (var r = 0u; r < rows; r++) {
        for (var q = 0u; q < CQ; q++) {
            for (var s = 0u; s < 4u; s++) {
                let j = j0 + 4u * q + s;
                if (j < p.n) { store(cbase, i0 + r, j, acc[q][s]); }
            }
        }
        for (var x = CQ; x < 4u * RQ * CQ; x++) {
            acc[x - CQ] = acc[x];
        }
    }
}

// ---- 8x8 vec4 register kernel ----
//
// llvmpipe runs invocations as SIMD lanes and a vec4 as four lane-wide registers, so component
// shuffles and transposes cost nothing, while a function-local array indexed by loops it cannot
// unroll (bounds from override constants) is spilled to memory. Hence: constant block sizes,
// straight-line code, and accumulators as plain named values.
//
// The plan only picks this kernel when K and both operands' contiguous axes are multiples of 4, so
// every quad is aligned. Rows/columns of a ragged last block are clamped to the last valid ones on
// load (their sums are computed but never stored).

// Eight rows or columns of a 4-deep K slice: `lo[x]`/`hi[x]` are the four K values of row (or
// column) x and 4 + x, or four consecutive rows/columns at K step x, as each use says.
struct Panel {
    lo: mat4x4<f32>,
    hi: mat4x4<f32>,
}

// lo[r] = a[i0 + r, k..k+3], hi[r] = a[i0 + 4 + r, k..k+3].
fn v8_a(base: u32, i0: u32, k: u32) -> Panel {
    if (TRANS_A) {
        // Stored [K, M] with M a multiple of 4: read quads along M, then transpose in registers.
        let q0 = base + i0 + k * p.m;
        let q1 = base + min(i0 + 4u, p.m - 4u) + k * p.m;
        return Panel(
            transpose(mat4x4<f32>(a_vec4(q0), a_vec4(q0 + p.m), a_vec4(q0 + 2u * p.m),
                                  a_vec4(q0 + 3u * p.m))),
            transpose(mat4x4<f32>(a_vec4(q1), a_vec4(q1 + p.m), a_vec4(q1 + 2u * p.m),
                                  a_vec4(q1 + 3u * p.m))));
    }
    let last = p.m - 1u;
    let r = base + k;
    return Panel(
        mat4x4<f32>(a_vec4(r + min(i0, last) * p.k), a_vec4(r + min(i0 + 1u, last) * p.k),
                    a_vec4(r + min(i0 + 2u, last) * p.k), a_vec4(r + min(i0 + 3u, last) * p.k)),
        mat4x4<f32>(a_vec4(r + min(i0 + 4u, last) * p.k), a_vec4(r + min(i0 + 5u, last) * p.k),
                    a_vec4(r + min(i0 + 6u, last) * p.k), a_vec4(r + min(i0 + 7u, last) * p.k)));
}

// lo[s] = b[k + s, j0..j0+3], hi[s] = b[k + s, j0+4..j0+7], so `lo * a_row` is a row's update.
fn v8_b(base: u32, k: u32, j0: u32) -> Panel {
    if (TRANS_B) {
        // Stored [N, K] (the Linear layout): each column's K quad is one vec4 along K.
        let last = p.n - 1u;
        let r = base + k;
        return Panel(
            transpose(mat4x4<f32>(b_vec4(r + min(j0, last) * p.k),
                                  b_vec4(r + min(j0 + 1u, last) * p.k),
                                  b_vec4(r + min(j0 + 2u, last) * p.k),
                                  b_vec4(r + min(j0 + 3u, last) * p.k))),
            transpose(mat4x4<f32>(b_vec4(r + min(j0 + 4u, last) * p.k),
                                  b_vec4(r + min(j0 + 5u, last) * p.k),
                                  b_vec4(r + min(j0 + 6u, last) * p.k),
                                  b_vec4(r + min(j0 + 7u, last) * p.k))));
    }
    let q0 = base + j0 + k * p.n;
    let q1 = base + min(j0 + 4u, p.n - 4u) + k * p.n;
    return Panel(
        mat4x4<f32>(b_vec4(q0), b_vec4(q0 + p.n), b_vec4(q0 + 2u * p.n), b_vec4(q0 + 3u * p.n)),
        mat4x4<f32>(b_vec4(q1), b_vec4(q1 + p.n), b_vec4(q1 + 2u * p.n), b_vec4(q1 + 3u * p.n)));
}

// The 8x8 block of one invocation: `rRl` / `rRh` hold row i0 + R, columns j0..j0+3 / j0+4..j0+7.
struct Block8 {
    r0l: vec4<f32>, r0h: vec4<f32>, r1l: vec4<f32>, r1h: vec4<f32>,
    r2l: vec4<f32>, r2h: vec4<f32>, r3l: vec4<f32>, r3h: vec4<f32>,
    r4l: vec4<f32>, r4h: vec4<f32>, r5l: vec4<f32>, r5h: vec4<f32>,
    r6l: vec4<f32>, r6h: vec4<f32>, r7l: vec4<f32>, r7h: vec4<f32>,
}

// The (unscaled) sums of the block at rows i0.., columns j0.. of batch matrices at `off`.
fn v8_block(off: vec2<u32>, i0: u32, j0: u32) -> Block8 {
    var c0l = vec4<f32>(0.0); var c0h = vec4<f32>(0.0);
    var c1l = vec4<f32>(0.0); var c1h = vec4<f32>(0.0);
    var c2l = vec4<f32>(0.0); var c2h = vec4<f32>(0.0);
    var c3l = vec4<f32>(0.0); var c3h = vec4<f32>(0.0);
    var c4l = vec4<f32>(0.0); var c4h = vec4<f32>(0.0);
    var c5l = vec4<f32>(0.0); var c5h = vec4<f32>(0.0);
    var c6l = vec4<f32>(0.0); var c6h = vec4<f32>(0.0);
    var c7l = vec4<f32>(0.0); var c7h = vec4<f32>(0.0);
    for (var k = 0u; k < p.k; k += 4u) {
        let a = v8_a(off.x, i0, k);
        let b = v8_b(off.y, k, j0);
        c0l += b.lo * a.lo[0]; c0h += b.hi * a.lo[0];
        c1l += b.lo * a.lo[1]; c1h += b.hi * a.lo[1];
        c2l += b.lo * a.lo[2]; c2h += b.hi * a.lo[2];
        c3l += b.lo * a.lo[3]; c3h += b.hi * a.lo[3];
        c4l += b.lo * a.hi[0]; c4h += b.hi * a.hi[0];
        c5l += b.lo * a.hi[1]; c5h += b.hi * a.hi[1];
        c6l += b.lo * a.hi[2]; c6h += b.hi * a.hi[2];
        c7l += b.lo * a.hi[3]; c7h += b.hi * a.hi[3];
    }
    return Block8(c0l, c0h, c1l, c1h, c2l, c2h, c3l, c3h,
                  c4l, c4h, c5l, c5h, c6l, c6h, c7l, c7h);
}

struct V8Tile {
    bi: u32,
    i0: u32,
    j0: u32,
    live: bool,
}

// This invocation's batch and block origin; `live` is false past the grid or the matrix.
fn v8_tile(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> V8Tile {
    let t = linear_wg(wg, nwg);
    let tiles = p.tiles_n * p.tiles_m;
    let bi = t / tiles;
    let tn = t % tiles % p.tiles_n;
    let tm = t % tiles / p.tiles_n;
    let j0 = (tn * WG_X + lid % WG_X) * 8u;
    let i0 = (tm * (WG / WG_X) + lid / WG_X) * 8u;
    return V8Tile(bi, i0, j0, t < tiles * p.batch && i0 < p.m && j0 < p.n);
}

fn epilogue4(acc: vec4<f32>, j: u32) -> vec4<f32> {
    var v = p.alpha * acc;
    if (HAS_BIAS) {
        v += vec4<f32>(f32(bias[j]), f32(bias[j + 1u]), f32(bias[j + 2u]), f32(bias[j + 3u]));
    }
    return vec4<f32>(activate(v.x), activate(v.y), activate(v.z), activate(v.w));
}

// Row i of the block as two aligned quads (N % 4 == 0, so a quad starting below N is whole).
fn store_row4(cbase: u32, i: u32, j0: u32, lo: vec4<f32>, hi: vec4<f32>) {
    if (i >= p.m) { return; }
    let o = (cbase + i * p.n + j0) >> 2u;
    c4[o] = elem4(epilogue4(lo, j0));
    if (j0 + 4u < p.n) { c4[o + 1u] = elem4(epilogue4(hi, j0 + 4u)); }
}

// Row i of the block element by element, for any N.
fn store_row1(cbase: u32, i: u32, j0: u32, lo: vec4<f32>, hi: vec4<f32>) {
    if (i >= p.m) { return; }
    for (var s = 0u; s < 4u; s++) {
        if (j0 + s < p.n) { store(cbase, i, j0 + s, lo[s]); }
        if (j0 + 4u + s < p.n) { store(cbase, i, j0 + 4u + s, hi[s]); }
    }
}

@compute @workgroup_size(WG)
fn mm_v8(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let t = v8_tile(wg, nwg, lid);
    if (!t.live) { return; }
    let b = v8_block(batch_offsets(t.bi), t.i0, t.j0);
    let cb = t.bi * p.m * p.n;
    store_row4(cb, t.i0, t.j0, b.r0l, b.r0h);
    store_row4(cb, t.i0 + 1u, t.j0, b.r1l, b.r1h);
    store_row4(cb, t.i0 + 2u, t.j0, b.r2l, b.r2h);
    store_row4(cb, t.i0 + 3u, t.j0, b.r3l, b.r3h);
    store_row4(cb, t.i0 + 4u, t.j0, b.r4l, b.r4h);
    store_row4(cb, t.i0 + 5u, t.j0, b.r5l, b.r5h);
    store_row4(cb, t.i0 + 6u, t.j0, b.r6l, b.r6h);
    store_row4(cb, t.i0 + 7u, t.j0, b.r7l, b.r7h);
}

@compute @workgroup_size(WG)
fn mm_v8_scalar(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let t = v8_tile(wg, nwg, lid);
    if (!t.live) { return; }
    let b = v8_block(batch_offsets(t.bi), t.i0, t.j0);
    let cb = t.bi * p.m * p.n;
    store_row1(cb, t.i0, t.j0, b.r0l, b.r0h);
    store_row1(cb, t.i0 + 1u, t.j0, b.r1l, b.r1h);
    store_row1(cb, t.i0 + 2u, t.j0, b.r2l, b.r2h);
    store_row1(cb, t.i0 + 3u, t.j0, b.r3l, b.r3h);
    store_row1(cb, t.i0 + 4u, t.j0, b.r4l, b.r4h);
    store_row1(cb, t.i0 + 5u, t.j0, b.r5l, b.r5h);
    store_row1(cb, t.i0 + 6u, t.j0, b.r6l, b.r6h);
    store_row1(cb, t.i0 + 7u, t.j0, b.r7l, b.r7h);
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
