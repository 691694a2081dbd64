// Convolutions as implicit GEMM: GEMM rows are output pixels, columns output channels, and the
// reduction runs over (input channel, ky, kx) read straight from the NCHW input (no im2col).
// Shapes come in the uniform block; tiles, fused epilogue and optional inputs are overrides.
//
// Binding order for conv2d entries: x, x2, weight, bias, residual, y. Optional inputs that are
// absent are bound to some other read-only tensor and never read (HAS_* = 0).
// Weight is `elem4`: packed layout [K, cout4] reads 4 output channels per load; the PyTorch
// layout [Cout, K] is read component-wise through the same binding.

#include "conv_common.wgsl"

// Register-blocked tile: TP (4 or 8) consecutive pixels of one output row x 4*TC4 (4 or 8)
// output channels per invocation, no workgroup memory (lavapipe: barriers are slow; vec4 weight
// loads and named accumulators, which stay in registers where a dynamically indexed array
// would spill to memory, are what pay).
@compute @workgroup_size(WG)
fn conv_reg(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let t = linear_wg(wg, nwg) * WG + lid;
    if (t >= p.tiles) { return; }
    let q0 = (t % p.co_tiles) * TC4;
    var rest = t / p.co_tiles;
    let ox0 = (rest % p.wo_tiles) * TP;
    rest = rest / p.wo_tiles;
    let oy = rest % p.ho;
    let img = rest / p.ho;

    // aJ / bJ: pixel ox0 + J, channels 4*q0.. and 4*q0+4..
    var a0 = vec4<f32>(0.0); var a1 = vec4<f32>(0.0); var a2 = vec4<f32>(0.0); var a3 = vec4<f32>(0.0);
    var a4 = vec4<f32>(0.0); var a5 = vec4<f32>(0.0); var a6 = vec4<f32>(0.0); var a7 = vec4<f32>(0.0);
    var b0 = vec4<f32>(0.0); var b1 = vec4<f32>(0.0); var b2 = vec4<f32>(0.0); var b3 = vec4<f32>(0.0);
    var b4 = vec4<f32>(0.0); var b5 = vec4<f32>(0.0); var b6 = vec4<f32>(0.0); var b7 = vec4<f32>(0.0);
    let iy0 = i32(oy * p.stride) - i32(p.pad_t);
    let ix0 = i32(ox0 * p.stride) - i32(p.pad_l);
    let s = i32(p.stride);
    for (var src = 0u; src <= HAS_X2; src++) {
        let cs = select(p.c1, p.c2, src == 1u);
        let cbase = select(0u, p.c1, src == 1u);
        for (var c = 0u; c < cs; c++) {
            let plane = (img * cs + c) * p.h;
            for (var ky = 0u; ky < p.kh; ky++) {
                let iy = iy0 + i32(ky);
                if (iy < 0 || iy >= i32(p.h)) { continue; }
                let row = (plane + u32(iy)) * p.w;
                if (WIN3 != 0u) {
                    // 3 taps at stride 1 share a window of TP + 2 inputs: load it once.
                    let kb = ((cbase + c) * p.kh + ky) * 3u;
                    let u0 = load_w4(kb, q0); let u1 = load_w4(kb + 1u, q0); let u2 = load_w4(kb + 2u, q0);
                    var v0 = vec4<f32>(0.0); var v1 = vec4<f32>(0.0); var v2 = vec4<f32>(0.0);
                    if (TC4 > 1u) { v0 = load_w4(kb, q0 + 1u); v1 = load_w4(kb + 1u, q0 + 1u); v2 = load_w4(kb + 2u, q0 + 1u); }
                    let e0 = xat(src, row, ix0); let e1 = xat(src, row, ix0 + 1);
                    let e2 = xat(src, row, ix0 + 2); let e3 = xat(src, row, ix0 + 3);
                    let e4 = xat(src, row, ix0 + 4); let e5 = xat(src, row, ix0 + 5);
                    a0 += e0 * u0 + e1 * u1 + e2 * u2; a1 += e1 * u0 + e2 * u1 + e3 * u2;
                    a2 += e2 * u0 + e3 * u1 + e4 * u2; a3 += e3 * u0 + e4 * u1 + e5 * u2;
                    if (TC4 > 1u) {
                        b0 += e0 * v0 + e1 * v1 + e2 * v2; b1 += e1 * v0 + e2 * v1 + e3 * v2;
                        b2 += e2 * v0 + e3 * v1 + e4 * v2; b3 += e3 * v0 + e4 * v1 + e5 * v2;
                    }
                    if (TP > 4u) {
                        let e6 = xat(src, row, ix0 + 6); let e7 = xat(src, row, ix0 + 7);
                        let e8 = xat(src, row, ix0 + 8); let e9 = xat(src, row, ix0 + 9);
                        a4 += e4 * u0 + e5 * u1 + e6 * u2; a5 += e5 * u0 + e6 * u1 + e7 * u2;
                        a6 += e6 * u0 + e7 * u1 + e8 * u2; a7 += e7 * u0 + e8 * u1 + e9 * u2;
                        if (TC4 > 1u) {
                            b4 += e4 * v0 + e5 * v1 + e6 * v2; b5 += e5 * v0 + e6 * v1 + e7 * v2;
                            b6 += e6 * v0 + e7 * v1 + e8 * v2; b7 += e7 * v0 + e8 * v1 + e9 * v2;
                        }
                    }
                    continue;
                }
                for (var kx = 0u; kx < p.kw; kx++) {
                    let k = ((cbase + c) * p.kh + ky) * p.kw + kx;
                    let w0 = load_w4(k, q0);
                    var w1 = vec4<f32>(0.0);
                    if (TC4 > 1u) { w1 = load_w4(k, q0 + 1u); }
                    let ix = ix0 + i32(kx);
                    let x0 = xat(src, row, ix);
                    let x1 = xat(src, row, ix + s);
                    let x2 = xat(src, row, ix + 2 * s);
                    let x3 = xat(src, row, ix + 3 * s);
                    a0 += x0 * w0; a1 += x1 * w0; a2 += x2 * w0; a3 += x3 * w0;
                    if (TC4 > 1u) { b0 += x0 * w1; b1 += x1 * w1; b2 += x2 * w1; b3 += x3 * w1; }
                    if (TP > 4u) {
                        let x4 = xat(src, row, ix + 4 * s);
                        let x5 = xat(src, row, ix + 5 * s);
                        let x6 = xat(src, row, ix + 6 * s);
                        let x7 = xat(src, row, ix + 7 * s);
                        a4 += x4 * w0; a5 += x5 * w0; a6 += x6 * w0; a7 += x7 * w0;
                        if (TC4 > 1u) { b4 += x4 * w1; b5 += x5 * w1; b6 += x6 * w1; b7 += x7 * w1; }
                    }
                }
            }
        }
    }
    let co0 = q0 * 4u;
    store_px(img, oy, ox0, co0, a0, b0);
    store_px(img, oy, ox0 + 1u, co0, a1, b1);
    store_px(img, oy, ox0 + 2u, co0, a2, b2);
    store_px(img, oy, ox0 + 3u, co0, a3, b3);
    if (TP > 4u) {
        store_px(img, oy, ox0 + 4u, co0, a4, b4);
        store_px(img, oy, ox0 + 5u, co0, a5, b5);
        store_px(img, oy, ox0 + 6u, co0, a6, b6);
        store_px(img, oy, ox0 + 7u, co0, a7, b7);
    }
}

// Workgroup-memory tile for GPUs: 64 pixels x 64 channels per workgroup of 256, K step 16,
// each invocation 4 x 4 outputs. Pixels are flattened over (image, oy, ox).
const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;
var<workgroup> xs: array<f32, 1024>; // [BK][BM]
var<workgroup> ws: array<f32, 1024>; // [BK][BN]

// Element (pixel m, reduction k) of the virtual im2col matrix, zero outside the image.
fn im2col(m: u32, k: u32) -> f32 {
    let npix = p.ho * p.wo;
    if (m >= p.n * npix || k >= p.ktot) { return 0.0; }
    let img = m / npix;
    let pix = m % npix;
    let oy = pix / p.wo;
    let ox = pix % p.wo;
    let kk = p.kh * p.kw;
    let ci = k / kk;
    let ky = (k % kk) / p.kw;
    let kx = k % p.kw;
    let iy = i32(oy * p.stride + ky) - i32(p.pad_t);
    let ix = i32(ox * p.stride + kx) - i32(p.pad_l);
    if (iy < 0 || iy >= i32(p.h) || ix < 0 || ix >= i32(p.w)) { return 0.0; }
    let sp = u32(iy) * p.w + u32(ix);
    if (ci < p.c1) {
        return load_x(0u, (img * p.c1 + ci) * p.h * p.w + sp);
    }
    if (HAS_X2 == 0u) { return 0.0; }
    return load_x(1u, (img * p.c2 + ci - p.c1) * p.h * p.w + sp);
}

@compute @workgroup_size(256)
fn conv_wg(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let t = linear_wg(wg, nwg);
    // Uniform exit: every invocation of the workgroup sees the same t, so barriers stay uniform.
    if (t >= p.tiles) { return; }
    let m0 = (t % p.m_tiles) * BM;
    let n0 = (t / p.m_tiles) * BN;
    let tm = lid % 16u;
    let tn = lid / 16u;
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) { acc[i] = vec4<f32>(0.0); }
    for (var k0 = 0u; k0 < p.ktot; k0 += BK) {
        for (var r = 0u; r < 4u; r++) {
            let e = lid + 256u * r;
            xs[e] = im2col(m0 + e % BM, k0 + e / BM);
            ws[e] = select(0.0, load_w1(k0 + e / BN, n0 + e % BN), k0 + e / BN < p.ktot);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let b = vec4<f32>(ws[kk * BN + tn], ws[kk * BN + tn + 16u],
                              ws[kk * BN + tn + 32u], ws[kk * BN + tn + 48u]);
            for (var i = 0u; i < 4u; i++) {
                acc[i] += xs[kk * BM + tm + 16u * i] * b;
            }
        }
        workgroupBarrier();
    }
    let npix = p.ho * p.wo;
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + tm + 16u * i;
        if (m >= p.n * npix) { continue; }
        for (var j = 0u; j < 4u; j++) {
            let co = n0 + tn + 16u * j;
            if (co < p.cout) { store(m / npix, co, m % npix, acc[i][j]); }
        }
    }
}

// Temporal conv1d along frames of a [B, F, C, H, W] clip: per (b, f) a GEMM of HW pixels x Cout
// over Cin * kt. Weight is PyTorch Conv1d [Cout, Cin, kt], or with PACKED [Cin * kt, round4(Cout)].
// Bias is [Cout], or [B, Cout] with bias_per_clip. Bindings: x, weight, bias, residual, y.
// (Adapters with 8-lane subgroups run temporal_sg.wgsl's frame GEMM, or conv_sg.wgsl's kernel
// with FRAMES_OUTER, instead.)
#include "temporal_params.wgsl"

@group(0) @binding(0) var<uniform> tp: TParams;
@group(0) @binding(1) var<storage, read> tx: array<elem>;
@group(0) @binding(2) var<storage, read> tw: array<elem>;
@group(0) @binding(3) var<storage, read> tbias: array<elem>;
@group(0) @binding(4) var<storage, read> tres: array<elem>;
@group(0) @binding(5) var<storage, read_write> ty: array<elem>;

const TCO: u32 = 4u; // output channels per invocation (4 pixels x 4 channels, named registers)

fn tx_at(i: u32, ok: bool) -> f32 {
    return select(0.0, f32(tx[tp.x_off + select(0u, i, ok)]), ok);
}

// Weights of output channels co0..co0+3 at input channel ci, tap dt; zero past Cout.
fn tw4(co0: u32, ci: u32, dt: u32) -> vec4<f32> {
    if (PACKED != 0u) {
        // Packed rows are zero-padded to round4(Cout) and co0 is a multiple of 4.
        let i = (ci * tp.kt + dt) * tp.cout4 * 4u + co0;
        return vec4<f32>(f32(tw[i]), f32(tw[i + 1u]), f32(tw[i + 2u]), f32(tw[i + 3u]));
    }
    var wv = vec4<f32>(0.0);
    let wi = (co0 * tp.cin + ci) * tp.kt + dt;
    let wstep = tp.cin * tp.kt;
    if (co0 < tp.cout) { wv.x = f32(tw[wi]); }
    if (co0 + 1u < tp.cout) { wv.y = f32(tw[wi + wstep]); }
    if (co0 + 2u < tp.cout) { wv.z = f32(tw[wi + 2u * wstep]); }
    if (co0 + 3u < tp.cout) { wv.w = f32(tw[wi + 3u * wstep]); }
    return wv;
}

fn tstore(clip: u32, fr: u32, co0: u32, px: u32, a: vec4<f32>) {
    if (px >= tp.hw) { return; }
    var v = a;
    for (var i = 0u; i < 4u; i++) {
        let co = co0 + i;
        if (co >= tp.cout) { return; }
        var r = v[i];
        if (HAS_BIAS != 0u) {
            r += f32(tbias[select(co, (tp.clip0 + clip) * tp.cout + co, tp.bias_per_clip != 0u)]);
        }
        let o = ((clip * tp.f + fr) * tp.cout + co) * tp.hw + px;
        if (HAS_RES != 0u) { r += f32(tres[tp.res_off + o]); }
        ty[tp.y_off + o] = elem(r);
    }
}

@compute @workgroup_size(WG)
fn temporal(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let t = linear_wg(wg, nwg) * WG + lid;
    if (t >= tp.tiles) { return; }
    let co0 = (t % tp.co_tiles) * TCO;
    var rest = t / tp.co_tiles;
    let px0 = (rest % tp.hw_tiles) * 4u;
    rest = rest / tp.hw_tiles;
    let fr = rest % tp.f;
    let clip = rest / tp.f;
    var a0 = vec4<f32>(0.0); var a1 = vec4<f32>(0.0); var a2 = vec4<f32>(0.0); var a3 = vec4<f32>(0.0);
    let ok0 = px0 < tp.hw; let ok1 = px0 + 1u < tp.hw; let ok2 = px0 + 2u < tp.hw; let ok3 = px0 + 3u < tp.hw;
    for (var dt = 0u; dt < tp.kt; dt++) {
        let fi = i32(fr + dt) - i32(tp.pad);
        if (fi < 0 || fi >= i32(tp.f)) { continue; }
        for (var ci = 0u; ci < tp.cin; ci++) {
            let wv = tw4(co0, ci, dt);
            let base = ((clip * tp.f + u32(fi)) * tp.cin + ci) * tp.hw + px0;
            a0 += tx_at(base, ok0) * wv;
            a1 += tx_at(base + 1u, ok1) * wv;
            a2 += tx_at(base + 2u, ok2) * wv;
            a3 += tx_at(base + 3u, ok3) * wv;
        }
    }
    tstore(clip, fr, co0, px0, a0);
    tstore(clip, fr, co0, px0 + 1u, a1);
    tstore(clip, fr, co0, px0 + 2u, a2);
    tstore(clip, fr, co0, px0 + 3u, a3);
}
