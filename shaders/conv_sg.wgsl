// conv2d for adapters whose subgroups are exactly 8 lanes: the same op, bindings and uniform as
// conv.wgsl's conv_reg (from conv_common.wgsl); a separate file because a module that uses
// subgroup builtins does not compile on devices without them.
//
// As matmul_sg.wgsl: on CPU Vulkan each storage load is a loop over the SIMD lanes and a
// broadcast from a constant lane is one shuffle. One subgroup computes 32 output pixels (flat over
// image, row, column, so deep low-resolution layers fill blocks too) x 64 output channels: lane l
// owns channels 8l..8l+7 of the block (two weight quads it loads itself), and the 32 pixels' input
// values are loaded four per lane and broadcast. Per reduction step a lane does 32 x 8 FMAs for
// 4 + 8 loaded values (conv_reg: 8 x 8 for 8 + 8). Padding taps are selects, not branches, so
// every lane stays active for the broadcasts; pixels past the end are clamped and not stored.

#include "conv_common.wgsl"

// Kernel size when the plan knows it is square and small (1 or 3), else 0 (read p.kh, p.kw): a
// constant trip count lets the compiler unroll the tap loops, whose per-iteration mask
// bookkeeping is otherwise a large share of a tap's cost on CPU Vulkan.
override KSIZE: u32 = 0u;

// Pixel geometry of the four pixels (m0 + 8 g + lane, g < 4) this lane loads.
struct SgPix {
    img: vec4<u32>,  // image index
    iy: vec4<i32>,   // top input row of the window
    ix: vec4<i32>,   // left input column of the window
}

fn sg_pixels(m0: u32, lane: u32) -> SgPix {
    let npix = p.ho * p.wo;
    let last = p.n * npix - 1u;
    let m = min(vec4<u32>(m0 + lane) + vec4<u32>(0u, 8u, 16u, 24u), vec4<u32>(last));
    let img = m / npix;
    let pix = m % npix;
    let oy = pix / p.wo;
    let ox = pix % p.wo;
    return SgPix(img, vec4<i32>(oy * p.stride) - i32(p.pad_t), vec4<i32>(ox * p.stride) - i32(p.pad_l));
}

// Branch-free loads: on CPU Vulkan a branch whose condition the compiler cannot prove uniform
// runs both sides under a lane mask, and each side's loads still loop over the lanes.

// Input element i of source src; with HAS_X2 = 0 the condition folds to the x load alone.
fn sg_x(src: u32, i: u32) -> f32 {
    if (HAS_X2 == 0u || src == 0u) { return f32(x[p.x_off + i]); }
    return f32(x2[p.x2_off + i]);
}

// load_w4 for the packed layout with the past-Cout check as a select.
fn sg_w4(k: u32, q: u32) -> vec4<f32> {
    if (PACKED == 0u) { return load_w4(k, q); }
    let w = vec4<f32>(wt[k * p.cout4 + min(q, p.cout4 - 1u)]);
    return select(vec4<f32>(0.0), w, q < p.cout4);
}

struct Taps {
    x0: f32,
    x1: f32,
    x2: f32,
    x3: f32,
}

// Input values of the lane's four pixels at tap (ky, kx) of channel c of source src (cs channels),
// zero on padding.
fn sg_taps(px: SgPix, src: u32, cs: u32, c: u32, ky: u32, kx: u32) -> Taps {
    let iy = px.iy + i32(ky);
    let ix = px.ix + i32(kx);
    let inside = (iy >= vec4<i32>(0)) & (iy < vec4<i32>(i32(p.h))) & (ix >= vec4<i32>(0))
        & (ix < vec4<i32>(i32(p.w)));
    let cy = vec4<u32>(clamp(iy, vec4<i32>(0), vec4<i32>(i32(p.h) - 1)));
    let cx = vec4<u32>(clamp(ix, vec4<i32>(0), vec4<i32>(i32(p.w) - 1)));
    let i = ((px.img * cs + c) * p.h + cy) * p.w + cx;
    return Taps(select(0.0, sg_x(src, i.x), inside.x), select(0.0, sg_x(src, i.y), inside.y),
                select(0.0, sg_x(src, i.z), inside.z), select(0.0, sg_x(src, i.w), inside.w));
}

// Flat pixel m's outputs for channels co0..co0+7, if the pixel and channels exist.
fn sg_store_px(m: u32, co0: u32, lo: vec4<f32>, hi: vec4<f32>) {
    let npix = p.ho * p.wo;
    if (m >= p.n * npix) { return; }
    let img = m / npix;
    let pix = m % npix;
    store4(img, co0, pix, lo);
    store4(img, co0 + 4u, pix, hi);
}

@compute @workgroup_size(WG)
fn conv_sg8(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(subgroup_id) sg: u32, @builtin(subgroup_invocation_id) lane: u32) {
    // Blocks past the grid compute a clamped block and store nothing, so no lane leaves early.
    let t = min(linear_wg(wg, nwg) * (WG / 8u) + sg, p.tiles - 1u);
    let q0 = (t % p.co_tiles) * 16u + 2u * lane;
    let m0 = (t / p.co_tiles) * 32u;
    let px = sg_pixels(m0, lane);
    let live = linear_wg(wg, nwg) * (WG / 8u) + sg < p.tiles;

    var a0l = vec4<f32>(0.0); var a0h = vec4<f32>(0.0); var a1l = vec4<f32>(0.0); var a1h = vec4<f32>(0.0);
    var a2l = vec4<f32>(0.0); var a2h = vec4<f32>(0.0); var a3l = vec4<f32>(0.0); var a3h = vec4<f32>(0.0);
    var a4l = vec4<f32>(0.0); var a4h = vec4<f32>(0.0); var a5l = vec4<f32>(0.0); var a5h = vec4<f32>(0.0);
    var a6l = vec4<f32>(0.0); var a6h = vec4<f32>(0.0); var a7l = vec4<f32>(0.0); var a7h = vec4<f32>(0.0);
    var a8l = vec4<f32>(0.0); var a8h = vec4<f32>(0.0); var a9l = vec4<f32>(0.0); var a9h = vec4<f32>(0.0);
    var a10l = vec4<f32>(0.0); var a10h = vec4<f32>(0.0); var a11l = vec4<f32>(0.0); var a11h = vec4<f32>(0.0);
    var a12l = vec4<f32>(0.0); var a12h = vec4<f32>(0.0); var a13l = vec4<f32>(0.0); var a13h = vec4<f32>(0.0);
    var a14l = vec4<f32>(0.0); var a14h = vec4<f32>(0.0); var a15l = vec4<f32>(0.0); var a15h = vec4<f32>(0.0);
    var a16l = vec4<f32>(0.0); var a16h = vec4<f32>(0.0); var a17l = vec4<f32>(0.0); var a17h = vec4<f32>(0.0);
    var a18l = vec4<f32>(0.0); var a18h = vec4<f32>(0.0); var a19l = vec4<f32>(0.0); var a19h = vec4<f32>(0.0);
    var a20l = vec4<f32>(0.0); var a20h = vec4<f32>(0.0); var a21l = vec4<f32>(0.0); var a21h = vec4<f32>(0.0);
    var a22l = vec4<f32>(0.0); var a22h = vec4<f32>(0.0); var a23l = vec4<f32>(0.0); var a23h = vec4<f32>(0.0);
    var a24l = vec4<f32>(0.0); var a24h = vec4<f32>(0.0); var a25l = vec4<f32>(0.0); var a25h = vec4<f32>(0.0);
    var a26l = vec4<f32>(0.0); var a26h = vec4<f32>(0.0); var a27l = vec4<f32>(0.0); var a27h = vec4<f32>(0.0);
    var a28l = vec4<f32>(0.0); var a28h = vec4<f32>(0.0); var a29l = vec4<f32>(0.0); var a29h = vec4<f32>(0.0);
    var a30l = vec4<f32>(0.0); var a30h = vec4<f32>(0.0); var a31l = vec4<f32>(0.0); var a31h = vec4<f32>(0.0);
    let kh = select(p.kh, KSIZE, KSIZE != 0u);
    let kw = select(p.kw, KSIZE, KSIZE != 0u);
    for (var src = 0u; src <= HAS_X2; src++) {
        let cs = select(p.c1, p.c2, src == 1u);
        let cbase = select(0u, p.c1, src == 1u);
        for (var c = 0u; c < cs; c++) {
            for (var ky = 0u; ky < kh; ky++) {
                for (var kx = 0u; kx < kw; kx++) {
                    let k = ((cbase + c) * kh + ky) * kw + kx;
                    let w0 = sg_w4(k, q0);
                    let w1 = sg_w4(k, q0 + 1u);
                    let v = sg_taps(px, src, cs, c, ky, kx);
                    let e0 = subgroupBroadcast(v.x0, 0u); a0l += e0 * w0; a0h += e0 * w1;
                    let e1 = subgroupBroadcast(v.x0, 1u); a1l += e1 * w0; a1h += e1 * w1;
                    let e2 = subgroupBroadcast(v.x0, 2u); a2l += e2 * w0; a2h += e2 * w1;
                    let e3 = subgroupBroadcast(v.x0, 3u); a3l += e3 * w0; a3h += e3 * w1;
                    let e4 = subgroupBroadcast(v.x0, 4u); a4l += e4 * w0; a4h += e4 * w1;
                    let e5 = subgroupBroadcast(v.x0, 5u); a5l += e5 * w0; a5h += e5 * w1;
                    let e6 = subgroupBroadcast(v.x0, 6u); a6l += e6 * w0; a6h += e6 * w1;
                    let e7 = subgroupBroadcast(v.x0, 7u); a7l += e7 * w0; a7h += e7 * w1;
                    let e8 = subgroupBroadcast(v.x1, 0u); a8l += e8 * w0; a8h += e8 * w1;
                    let e9 = subgroupBroadcast(v.x1, 1u); a9l += e9 * w0; a9h += e9 * w1;
                    let e10 = subgroupBroadcast(v.x1, 2u); a10l += e10 * w0; a10h += e10 * w1;
                    let e11 = subgroupBroadcast(v.x1, 3u); a11l += e11 * w0; a11h += e11 * w1;
                    let e12 = subgroupBroadcast(v.x1, 4u); a12l += e12 * w0; a12h += e12 * w1;
                    let e13 = subgroupBroadcast(v.x1, 5u); a13l += e13 * w0; a13h += e13 * w1;
                    let e14 = subgroupBroadcast(v.x1, 6u); a14l += e14 * w0; a14h += e14 * w1;
                    let e15 = subgroupBroadcast(v.x1, 7u); a15l += e15 * w0; a15h += e15 * w1;
                    let e16 = subgroupBroadcast(v.x2, 0u); a16l += e16 * w0; a16h += e16 * w1;
                    let e17 = subgroupBroadcast(v.x2, 1u); a17l += e17 * w0; a17h += e17 * w1;
                    let e18 = subgroupBroadcast(v.x2, 2u); a18l += e18 * w0; a18h += e18 * w1;
                    let e19 = subgroupBroadcast(v.x2, 3u); a19l += e19 * w0; a19h += e19 * w1;
                    let e20 = subgroupBroadcast(v.x2, 4u); a20l += e20 * w0; a20h += e20 * w1;
                    let e21 = subgroupBroadcast(v.x2, 5u); a21l += e21 * w0; a21h += e21 * w1;
                    let e22 = subgroupBroadcast(v.x2, 6u); a22l += e22 * w0; a22h += e22 * w1;
                    let e23 = subgroupBroadcast(v.x2, 7u); a23l += e23 * w0; a23h += e23 * w1;
                    let e24 = subgroupBroadcast(v.x3, 0u); a24l += e24 * w0; a24h += e24 * w1;
                    let e25 = subgroupBroadcast(v.x3, 1u); a25l += e25 * w0; a25h += e25 * w1;
                    let e26 = subgroupBroadcast(v.x3, 2u); a26l += e26 * w0; a26h += e26 * w1;
                    let e27 = subgroupBroadcast(v.x3, 3u); a27l += e27 * w0; a27h += e27 * w1;
                    let e28 = subgroupBroadcast(v.x3, 4u); a28l += e28 * w0; a28h += e28 * w1;
                    let e29 = subgroupBroadcast(v.x3, 5u); a29l += e29 * w0; a29h += e29 * w1;
                    let e30 = subgroupBroadcast(v.x3, 6u); a30l += e30 * w0; a30h += e30 * w1;
                    let e31 = subgroupBroadcast(v.x3, 7u); a31l += e31 * w0; a31h += e31 * w1;
                }
            }
        }
    }
    if (!live) { return; }
    let co0 = q0 * 4u;
    sg_store_px(m0 + 0u, co0, a0l, a0h);
    sg_store_px(m0 + 1u, co0, a1l, a1h);
    sg_store_px(m0 + 2u, co0, a2l, a2h);
    sg_store_px(m0 + 3u, co0, a3l, a3h);
    sg_store_px(m0 + 4u, co0, a4l, a4h);
    sg_store_px(m0 + 5u, co0, a5l, a5h);
    sg_store_px(m0 + 6u, co0, a6l, a6h);
    sg_store_px(m0 + 7u, co0, a7l, a7h);
    sg_store_px(m0 + 8u, co0, a8l, a8h);
    sg_store_px(m0 + 9u, co0, a9l, a9h);
    sg_store_px(m0 + 10u, co0, a10l, a10h);
    sg_store_px(m0 + 11u, co0, a11l, a11h);
    sg_store_px(m0 + 12u, co0, a12l, a12h);
    sg_store_px(m0 + 13u, co0, a13l, a13h);
    sg_store_px(m0 + 14u, co0, a14l, a14h);
    sg_store_px(m0 + 15u, co0, a15l, a15h);
    sg_store_px(m0 + 16u, co0, a16l, a16h);
    sg_store_px(m0 + 17u, co0, a17l, a17h);
    sg_store_px(m0 + 18u, co0, a18l, a18h);
    sg_store_px(m0 + 19u, co0, a19l, a19h);
    sg_store_px(m0 + 20u, co0, a20l, a20h);
    sg_store_px(m0 + 21u, co0, a21l, a21h);
    sg_store_px(m0 + 22u, co0, a22l, a22h);
    sg_store_px(m0 + 23u, co0, a23l, a23h);
    sg_store_px(m0 + 24u, co0, a24l, a24h);
    sg_store_px(m0 + 25u, co0, a25l, a25h);
    sg_store_px(m0 + 26u, co0, a26l, a26h);
    sg_store_px(m0 + 27u, co0, a27l, a27h);
    sg_store_px(m0 + 28u, co0, a28l, a28h);
    sg_store_px(m0 + 29u, co0, a29l, a29h);
    sg_store_px(m0 + 30u, co0, a30l, a30h);
    sg_store_px(m0 + 31u, co0, a31l, a31h);
}
