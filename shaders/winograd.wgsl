// Winograd F(4x4, 3x3) for stride-1 3x3 conv2d: each 4x4 output tile comes from a 6x6 input
// tile through Y = A^T [ sum_c (G g_c G^T) * (B^T d_c B) ] A, so the 36 element-wise products,
// summed over input channels, are 36 independent GEMMs [Cout, Cin] x [Cin, tiles] run by the
// matmul op's kernel between the input and output transforms. 36 multiplies per 16 outputs and
// channel instead of 144: on CPU Vulkan, where the GEMM kernel and the direct conv run at about
// the same FLOP rate, that is the speed-up (measured in src/ops/conv/winograd.rs).
//
// The matrices are Lavin & Gray's for the points 0, 1, -1, 2, -2, inf. The transforms are
// written as row combinations (vector adds) followed by a per-row scalar formula, because a
// private array indexed in a loop costs lavapipe far more than named values. Scratch (U, V, M)
// is f32 whatever `elem` is: with f16 scratch the transform's gains of up to 8x would cost
// about 18x the error of f16 inputs alone (see the module docs).
//
// Entries: wino_weight (U from the conv weight), wino_input (V from x and x2 for one chunk of
// tiles), wino_output (y from M for the same chunk, with the conv epilogue).

struct Params {
    c1: u32,
    c2: u32,
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    cout4: u32,   // packed weight row length in vec4s
    ho: u32,
    wo: u32,
    pad_t: u32,
    pad_l: u32,
    tiles_x: u32, // 4x4 output tiles per row
    tiles_y: u32,
    tiles: u32,   // n * tiles_y * tiles_x
    t0: u32,      // first tile of this chunk
    nt: u32,      // tiles in this chunk
    ld: u32,      // row length of V and M: nt rounded up to 4 (the GEMM's vec4 loads)
    alpha: f32,
    beta: f32,
    bias_frames: u32, // 0: bias [Cout]; f > 0: bias [N / f, Cout]
    epilogue: u32,    // activation code | 256 (bias) | 512 (residual)
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;

override WG: u32 = 64u;
override HAS_X2: u32 = 0u;
override PACKED: u32 = 0u;
// U stored [36, Cin, Cout] and M [36, tiles, Cout] (the GEMMs run as V^T U^T) instead of
// [36, Cout, Cin] and [36, Cout, tiles]: the matmul kernel's 32-row x 64-column blocks then
// run over tiles x Cout, which wastes less where tiles are few and Cout is a multiple of 64.
override TILES_AS_ROWS: u32 = 0u;

#include "activation.wgsl"

fn global_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

// A row of six values.
struct R6 {
    lo: vec4<f32>,
    hi: vec2<f32>,
}

fn r6_axpy(a: R6, s: f32, b: R6) -> R6 {
    return R6(a.lo + s * b.lo, a.hi + s * b.hi);
}

fn r6_add(a: R6, b: R6) -> R6 {
    return R6(a.lo + b.lo, a.hi + b.hi);
}

fn r6_sub(a: R6, b: R6) -> R6 {
    return R6(a.lo - b.lo, a.hi - b.hi);
}

fn r6_scale(s: f32, a: R6) -> R6 {
    return R6(s * a.lo, s * a.hi);
}

// B^T v for one row v (so applied to a tile's rows it is the right product by B).
fn bt_row(v: R6) -> R6 {
    let a = v.lo.x; let b = v.lo.y; let c = v.lo.z; let d = v.lo.w; let e = v.hi.x; let f = v.hi.y;
    return R6(vec4<f32>(4.0 * a - 5.0 * c + e,
                        -4.0 * (b + c) + d + e,
                        4.0 * (b - c) - d + e,
                        2.0 * (d - b) - c + e),
              vec2<f32>(2.0 * (b - d) - c + e,
                        4.0 * b - 5.0 * d + f));
}

// ---- weight transform: U[xi][co][ci] = (G g G^T)[xi], g the 3x3 kernel of (co, ci) ----

@group(0) @binding(1) var<storage, read> wt: array<elem4>;
@group(0) @binding(2) var<storage, read_write> u: array<f32>;

fn weight_at(co: u32, ci: u32, tap: u32) -> f32 {
    var i = (co * p.cin + ci) * 9u + tap;
    if (PACKED != 0u) { i = (ci * 9u + tap) * p.cout4 * 4u + co; }
    return f32(wt[i / 4u][i % 4u]);
}

fn weight_row(co: u32, ci: u32, ky: u32) -> vec3<f32> {
    return vec3<f32>(weight_at(co, ci, 3u * ky), weight_at(co, ci, 3u * ky + 1u),
                     weight_at(co, ci, 3u * ky + 2u));
}

// G v for one row of three taps.
fn g_row(v: vec3<f32>) -> R6 {
    let s = v.x + v.z;
    return R6(vec4<f32>(0.25 * v.x, -(s + v.y) / 6.0, (v.y - s) / 6.0,
                        v.x / 24.0 + v.y / 12.0 + v.z / 6.0),
              vec2<f32>(v.x / 24.0 - v.y / 12.0 + v.z / 6.0, v.z));
}

fn store_u(row: u32, co: u32, ci: u32, v: R6) {
    let plane = p.cout * p.cin;
    var i = (6u * row * p.cout + co) * p.cin + ci;
    if (TILES_AS_ROWS != 0u) { i = (6u * row * p.cin + ci) * p.cout + co; }
    u[i] = v.lo.x;
    u[i + plane] = v.lo.y;
    u[i + 2u * plane] = v.lo.z;
    u[i + 3u * plane] = v.lo.w;
    u[i + 4u * plane] = v.hi.x;
    u[i + 5u * plane] = v.hi.y;
}

@compute @workgroup_size(WG)
fn wino_weight(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let i = global_index(wg, nwg, lid);
    if (i >= p.cout * p.cin) { return; }
    let co = i / p.cin;
    let ci = i % p.cin;
    let g0 = weight_row(co, ci, 0u);
    let g1 = weight_row(co, ci, 1u);
    let g2 = weight_row(co, ci, 2u);
    // Rows of G g, then each row times G^T.
    let s = g0 + g2;
    store_u(0u, co, ci, g_row(0.25 * g0));
    store_u(1u, co, ci, g_row(-(s + g1) / 6.0));
    store_u(2u, co, ci, g_row((g1 - s) / 6.0));
    store_u(3u, co, ci, g_row(g0 / 24.0 + g1 / 12.0 + g2 / 6.0));
    store_u(4u, co, ci, g_row(g0 / 24.0 - g1 / 12.0 + g2 / 6.0));
    store_u(5u, co, ci, g_row(g2));
}

// ---- input transform: V[xi][c][t] = (B^T d B)[xi], d the 6x6 input tile of tile t ----

@group(0) @binding(1) var<storage, read> x: array<elem>;
@group(0) @binding(2) var<storage, read> x2: array<elem>;
@group(0) @binding(3) var<storage, read_write> v: array<f32>;

// Image, top input row and left input column of tile t's 6x6 window.
struct TileOrigin {
    img: u32,
    iy: i32,
    ix: i32,
}

fn tile_origin(t: u32) -> TileOrigin {
    let per_img = p.tiles_y * p.tiles_x;
    let r = t % per_img;
    return TileOrigin(t / per_img, i32(4u * (r / p.tiles_x)) - i32(p.pad_t),
                      i32(4u * (r % p.tiles_x)) - i32(p.pad_l));
}

// Branch-free: the index is clamped into the image and padding is a select, so the lanes of a
// SIMD group never diverge.
fn x_at(base: u32, from_x2: bool, iy: i32, ix: i32) -> f32 {
    let inside = iy >= 0 && iy < i32(p.h) && ix >= 0 && ix < i32(p.w);
    let i = base + u32(clamp(iy, 0, i32(p.h) - 1)) * p.w + u32(clamp(ix, 0, i32(p.w) - 1));
    var val = 0.0;
    if (HAS_X2 != 0u && from_x2) { val = f32(x2[i]); } else { val = f32(x[i]); }
    return select(0.0, val, inside);
}

fn input_row(base: u32, from_x2: bool, iy: i32, ix: i32) -> R6 {
    return R6(vec4<f32>(x_at(base, from_x2, iy, ix), x_at(base, from_x2, iy, ix + 1),
                        x_at(base, from_x2, iy, ix + 2), x_at(base, from_x2, iy, ix + 3)),
              vec2<f32>(x_at(base, from_x2, iy, ix + 4), x_at(base, from_x2, iy, ix + 5)));
}

fn store_v(row: u32, c: u32, tl: u32, r: R6) {
    let plane = p.cin * p.ld;
    let i = (6u * row * p.cin + c) * p.ld + tl;
    v[i] = r.lo.x;
    v[i + plane] = r.lo.y;
    v[i + 2u * plane] = r.lo.z;
    v[i + 3u * plane] = r.lo.w;
    v[i + 4u * plane] = r.hi.x;
    v[i + 5u * plane] = r.hi.y;
}

@compute @workgroup_size(WG)
fn wino_input(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let i = global_index(wg, nwg, lid);
    if (i >= p.cin * p.ld) { return; }
    let c = i / p.ld;
    let tl = i % p.ld;
    // Columns past the chunk (the GEMM's padding to 4) read a clamped tile and store zeros.
    let live = tl < p.nt;
    let o = tile_origin(min(p.t0 + tl, p.tiles - 1u));
    let from_x2 = c >= p.c1;
    var base = (o.img * p.c1 + c) * p.h * p.w;
    if (HAS_X2 != 0u && from_x2) { base = (o.img * p.c2 + c - p.c1) * p.h * p.w; }
    let d0 = input_row(base, from_x2, o.iy, o.ix);
    let d1 = input_row(base, from_x2, o.iy + 1, o.ix);
    let d2 = input_row(base, from_x2, o.iy + 2, o.ix);
    let d3 = input_row(base, from_x2, o.iy + 3, o.ix);
    let d4 = input_row(base, from_x2, o.iy + 4, o.ix);
    let d5 = input_row(base, from_x2, o.iy + 5, o.ix);
    // Rows of B^T d, then each row times B.
    let k = select(0.0, 1.0, live);
    store_v(0u, c, tl, r6_scale(k, bt_row(r6_add(r6_axpy(r6_scale(4.0, d0), -5.0, d2), d4))));
    store_v(1u, c, tl, r6_scale(k, bt_row(r6_add(r6_axpy(d3, -4.0, r6_add(d1, d2)), d4))));
    store_v(2u, c, tl, r6_scale(k, bt_row(r6_add(r6_sub(r6_scale(4.0, r6_sub(d1, d2)), d3), d4))));
    store_v(3u, c, tl, r6_scale(k, bt_row(r6_add(r6_sub(r6_scale(2.0, r6_sub(d3, d1)), d2), d4))));
    store_v(4u, c, tl, r6_scale(k, bt_row(r6_add(r6_sub(r6_scale(2.0, r6_sub(d1, d3)), d2), d4))));
    store_v(5u, c, tl, r6_scale(k, bt_row(r6_add(r6_axpy(r6_scale(4.0, d1), -5.0, d3), d5))));
}

// ---- output transform: y tile = A^T M A, M[xi][co][t] the GEMMs' result, then the epilogue ----

@group(0) @binding(1) var<storage, read> m: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<elem>;
@group(0) @binding(3) var<storage, read> res: array<elem>;
@group(0) @binding(4) var<storage, read_write> y: array<elem>;

// Row `row` of tile tl's 6x6 M for output channel co, times A (A^T applied to the row).
fn m_row_times_a(row: u32, co: u32, tl: u32) -> vec4<f32> {
    let plane = p.cout * p.ld;
    var i = (6u * row * p.cout + co) * p.ld + tl;
    if (TILES_AS_ROWS != 0u) { i = (6u * row * p.ld + tl) * p.cout + co; }
    let a = m[i]; let b = m[i + plane]; let c = m[i + 2u * plane];
    let d = m[i + 3u * plane]; let e = m[i + 4u * plane]; let f = m[i + 5u * plane];
    return vec4<f32>(a + b + c + d + e, b - c + 2.0 * (d - e), b + c + 4.0 * (d + e),
                     b - c + 8.0 * (d - e) + f);
}

// One output row of four pixels through out = act(acc + bias) + residual, past the edge skipped.
fn store_y_row(img: u32, co: u32, oy: u32, ox: u32, acc: vec4<f32>) {
    if (oy >= p.ho) { return; }
    var b = 0.0;
    if ((p.epilogue & 256u) != 0u) {
        var bi = co;
        if (p.bias_frames != 0u) { bi = (img / p.bias_frames) * p.cout + co; }
        b = f32(bias[bi]);
    }
    let row = ((img * p.cout + co) * p.ho + oy) * p.wo;
    for (var s = 0u; s < 4u; s++) {
        if (ox + s < p.wo) {
            var val = unary_act(p.epilogue & 255u, acc[s] + b, p.alpha, p.beta);
            if ((p.epilogue & 512u) != 0u) { val += f32(res[row + ox + s]); }
            y[row + ox + s] = elem(val);
        }
    }
}

@compute @workgroup_size(WG)
fn wino_output(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let i = global_index(wg, nwg, lid);
    if (i >= p.cout * p.nt) { return; }
    let co = i / p.nt;
    let tl = i % p.nt;
    let t = p.t0 + tl;
    let per_img = p.tiles_y * p.tiles_x;
    let img = t / per_img;
    let r = t % per_img;
    let oy = 4u * (r / p.tiles_x);
    let ox = 4u * (r % p.tiles_x);
    let q0 = m_row_times_a(0u, co, tl);
    let q1 = m_row_times_a(1u, co, tl);
    let q2 = m_row_times_a(2u, co, tl);
    let q3 = m_row_times_a(3u, co, tl);
    let q4 = m_row_times_a(4u, co, tl);
    let q5 = m_row_times_a(5u, co, tl);
    // Rows of A^T (M A).
    store_y_row(img, co, oy, ox, q0 + q1 + q2 + q3 + q4);
    store_y_row(img, co, oy + 1u, ox, q1 - q2 + 2.0 * (q3 - q4));
    store_y_row(img, co, oy + 2u, ox, q1 + q2 + 4.0 * (q3 + q4));
    store_y_row(img, co, oy + 3u, ox, q1 - q2 + 8.0 * (q3 - q4) + q5);
}
