// conv2d for adapters whose subgroups are exactly 8 lanes: the same op, bindings and uniform as
// conv.wgsl's conv_reg (from conv_common.wgsl); a separate file because a module that uses
// subgroup builtins does not compile on devices without them.
//
// As matmul_sg.wgsl: on CPU Vulkan each storage load is a loop over the SIMD lanes and a
// broadcast from a constant lane is one shuffle. A subgroup computes a block of output pixels
// (flat over image, row, column, so deep low-resolution layers fill blocks too) x output
// channels; the block's input values are loaded by the lanes in turn and broadcast, and each
// lane owns some output channels (weight quads it loads itself).
// - conv_sg8: 32 pixels x 64 channels. Lane l owns channels 8l..8l+7 and loads 4 pixels.
// - conv_sg8_c32: 64 pixels x 32 channels, for 32-channel layers (which would leave half of
//   conv_sg8's block idle). Lane l owns channels 4l..4l+3 and loads 8 pixels.
// Both do 64 vec4 FMAs per reduction step. Padding taps are selects, not branches, so every lane
// stays active for the broadcasts; pixels past the end are clamped and not stored. The 32
// (or 64) accumulators are spelled out because the compiler keeps named vectors in registers.
//
// With FRAMES_OUTER the tensors are [N, H, C, W] (a clip with H = frames): the temporal conv.

#include "conv_common.wgsl"

// Kernel height and width when the plan knows them (1 or 3), else 0 (read p.kh, p.kw): a
// constant trip count lets the compiler unroll the tap loops, whose per-iteration mask
// bookkeeping is otherwise a large share of a tap's cost on CPU Vulkan.
override KH: u32 = 0u;
override KW: u32 = 0u;

// Pixel geometry of four pixels (m0 + 8 g + lane for four consecutive g) one lane loads.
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

// Input values of a lane's four pixels at tap (ky, kx) of channel c of source src (cs
// channels), zero on padding.
fn sg_taps(px: SgPix, src: u32, cs: u32, c: u32, ky: u32, kx: u32) -> Taps {
    let iy = px.iy + i32(ky);
    let ix = px.ix + i32(kx);
    let inside = (iy >= vec4<i32>(0)) & (iy < vec4<i32>(i32(p.h))) & (ix >= vec4<i32>(0))
        & (ix < vec4<i32>(i32(p.w)));
    let cy = vec4<u32>(clamp(iy, vec4<i32>(0), vec4<i32>(i32(p.h) - 1)));
    let cx = vec4<u32>(clamp(ix, vec4<i32>(0), vec4<i32>(i32(p.w) - 1)));
    var i = ((px.img * cs + c) * p.h + cy) * p.w + cx;
    if (FRAMES_OUTER != 0u) { i = ((px.img * p.h + cy) * cs + c) * p.w + cx; }
    return Taps(select(0.0, sg_x(src, i.x), inside.x), select(0.0, sg_x(src, i.y), inside.y),
                select(0.0, sg_x(src, i.z), inside.z), select(0.0, sg_x(src, i.w), inside.w));
}

// Flat pixel m's outputs for channels co0..co0+3, if the pixel exists.
fn sg_store4(m: u32, co0: u32, a: vec4<f32>) {
    let npix = p.ho * p.wo;
    if (m >= p.n * npix) { return; }
    store4(m / npix, co0, m % npix, a);
}

fn sg_kh() -> u32 { return select(p.kh, KH, KH != 0u); }
fn sg_kw() -> u32 { return select(p.kw, KW, KW != 0u); }

// 32 pixels x 64 channels per subgroup.
@compute @workgroup_size(WG)
fn conv_sg8(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(subgroup_id) sg: u32, @builtin(subgroup_invocation_id) lane: u32) {
    // Blocks past the grid compute a clamped block and store nothing, so no lane leaves early.
    let t = min(linear_wg(wg, nwg) * (WG / 8u) + sg, p.tiles - 1u);
    let q0 = (t % p.co_tiles) * 16u + 2u * lane;
    let m0 = (t / p.co_tiles) * 32u;
    let px0 = sg_pixels(m0 + 0u, lane);
    let live = linear_wg(wg, nwg) * (WG / 8u) + sg < p.tiles;

    var a0l = vec4<f32>(0.0); var a0h = vec4<f32>(0.0); var a1l = vec4<f32>(0.0); var a1h = vec4<f32>(0.0); var a2l = vec4<f32>(0.0); var a2h = vec4<f32>(0.0); var a3l = vec4<f32>(0.0); var a3h = vec4<f32>(0.0);
    var a4l = vec4<f32>(0.0); var a4h = vec4<f32>(0.0); var a5l = vec4<f32>(0.0); var a5h = vec4<f32>(0.0); var a6l = vec4<f32>(0.0); var a6h = vec4<f32>(0.0); var a7l = vec4<f32>(0.0); var a7h = vec4<f32>(0.0);
    var a8l = vec4<f32>(0.0); var a8h = vec4<f32>(0.0); var a9l = vec4<f32>(0.0); var a9h = vec4<f32>(0.0); var a10l = vec4<f32>(0.0); var a10h = vec4<f32>(0.0); var a11l = vec4<f32>(0.0); var a11h = vec4<f32>(0.0);
    var a12l = vec4<f32>(0.0); var a12h = vec4<f32>(0.0); var a13l = vec4<f32>(0.0); var a13h = vec4<f32>(0.0); var a14l = vec4<f32>(0.0); var a14h = vec4<f32>(0.0); var a15l = vec4<f32>(0.0); var a15h = vec4<f32>(0.0);
    var a16l = vec4<f32>(0.0); var a16h = vec4<f32>(0.0); var a17l = vec4<f32>(0.0); var a17h = vec4<f32>(0.0); var a18l = vec4<f32>(0.0); var a18h = vec4<f32>(0.0); var a19l = vec4<f32>(0.0); var a19h = vec4<f32>(0.0);
    var a20l = vec4<f32>(0.0); var a20h = vec4<f32>(0.0); var a21l = vec4<f32>(0.0); var a21h = vec4<f32>(0.0); var a22l = vec4<f32>(0.0); var a22h = vec4<f32>(0.0); var a23l = vec4<f32>(0.0); var a23h = vec4<f32>(0.0);
    var a24l = vec4<f32>(0.0); var a24h = vec4<f32>(0.0); var a25l = vec4<f32>(0.0); var a25h = vec4<f32>(0.0); var a26l = vec4<f32>(0.0); var a26h = vec4<f32>(0.0); var a27l = vec4<f32>(0.0); var a27h = vec4<f32>(0.0);
    var a28l = vec4<f32>(0.0); var a28h = vec4<f32>(0.0); var a29l = vec4<f32>(0.0); var a29h = vec4<f32>(0.0); var a30l = vec4<f32>(0.0); var a30h = vec4<f32>(0.0); var a31l = vec4<f32>(0.0); var a31h = vec4<f32>(0.0);
    let kh = sg_kh();
    let kw = sg_kw();
    for (var src = 0u; src <= HAS_X2; src++) {
        let cs = select(p.c1, p.c2, src == 1u);
        let cbase = select(0u, p.c1, src == 1u);
        for (var c = 0u; c < cs; c++) {
            for (var ky = 0u; ky < kh; ky++) {
                for (var kx = 0u; kx < kw; kx++) {
                    let k = ((cbase + c) * kh + ky) * kw + kx;
                    let w0 = sg_w4(k, q0);
                    let w1 = sg_w4(k, q0 + 1u);
                    let v0 = sg_taps(px0, src, cs, c, ky, kx);
                    let e0 = subgroupBroadcast(v0.x0, 0u); a0l += e0 * w0; a0h += e0 * w1;
                    let e1 = subgroupBroadcast(v0.x0, 1u); a1l += e1 * w0; a1h += e1 * w1;
                    let e2 = subgroupBroadcast(v0.x0, 2u); a2l += e2 * w0; a2h += e2 * w1;
                    let e3 = subgroupBroadcast(v0.x0, 3u); a3l += e3 * w0; a3h += e3 * w1;
                    let e4 = subgroupBroadcast(v0.x0, 4u); a4l += e4 * w0; a4h += e4 * w1;
                    let e5 = subgroupBroadcast(v0.x0, 5u); a5l += e5 * w0; a5h += e5 * w1;
                    let e6 = subgroupBroadcast(v0.x0, 6u); a6l += e6 * w0; a6h += e6 * w1;
                    let e7 = subgroupBroadcast(v0.x0, 7u); a7l += e7 * w0; a7h += e7 * w1;
                    let e8 = subgroupBroadcast(v0.x1, 0u); a8l += e8 * w0; a8h += e8 * w1;
                    let e9 = subgroupBroadcast(v0.x1, 1u); a9l += e9 * w0; a9h += e9 * w1;
                    let e10 = subgroupBroadcast(v0.x1, 2u); a10l += e10 * w0; a10h += e10 * w1;
                    let e11 = subgroupBroadcast(v0.x1, 3u); a11l += e11 * w0; a11h += e11 * w1;
                    let e12 = subgroupBroadcast(v0.x1, 4u); a12l += e12 * w0; a12h += e12 * w1;
                    let e13 = subgroupBroadcast(v0.x1, 5u); a13l += e13 * w0; a13h += e13 * w1;
                    let e14 = subgroupBroadcast(v0.x1, 6u); a14l += e14 * w0; a14h += e14 * w1;
                    let e15 = subgroupBroadcast(v0.x1, 7u); a15l += e15 * w0; a15h += e15 * w1;
                    let e16 = subgroupBroadcast(v0.x2, 0u); a16l += e16 * w0; a16h += e16 * w1;
                    let e17 = subgroupBroadcast(v0.x2, 1u); a17l += e17 * w0; a17h += e17 * w1;
                    let e18 = subgroupBroadcast(v0.x2, 2u); a18l += e18 * w0; a18h += e18 * w1;
                    let e19 = subgroupBroadcast(v0.x2, 3u); a19l += e19 * w0; a19h += e19 * w1;
                    let e20 = subgroupBroadcast(v0.x2, 4u); a20l += e20 * w0; a20h += e20 * w1;
                    let e21 = subgroupBroadcast(v0.x2, 5u); a21l += e21 * w0; a21h += e21 * w1;
                    let e22 = subgroupBroadcast(v0.x2, 6u); a22l += e22 * w0; a22h += e22 * w1;
                    let e23 = subgroupBroadcast(v0.x2, 7u); a23l += e23 * w0; a23h += e23 * w1;
                    let e24 = subgroupBroadcast(v0.x3, 0u); a24l += e24 * w0; a24h += e24 * w1;
                    let e25 = subgroupBroadcast(v0.x3, 1u); a25l += e25 * w0; a25h += e25 * w1;
                    let e26 = subgroupBroadcast(v0.x3, 2u); a26l += e26 * w0; a26h += e26 * w1;
                    let e27 = subgroupBroadcast(v0.x3, 3u); a27l += e27 * w0; a27h += e27 * w1;
                    let e28 = subgroupBroadcast(v0.x3, 4u); a28l += e28 * w0; a28h += e28 * w1;
                    let e29 = subgroupBroadcast(v0.x3, 5u); a29l += e29 * w0; a29h += e29 * w1;
                    let e30 = subgroupBroadcast(v0.x3, 6u); a30l += e30 * w0; a30h += e30 * w1;
                    let e31 = subgroupBroadcast(v0.x3, 7u); a31l += e31 * w0; a31h += e31 * w1;
                }
            }
        }
    }
    if (!live) { return; }
    let co0 = q0 * 4u;
    sg_store4(m0 + 0u, co0, a0l); sg_store4(m0 + 0u, co0 + 4u, a0h);
    sg_store4(m0 + 1u, co0, a1l); sg_store4(m0 + 1u, co0 + 4u, a1h);
    sg_store4(m0 + 2u, co0, a2l); sg_store4(m0 + 2u, co0 + 4u, a2h);
    sg_store4(m0 + 3u, co0, a3l); sg_store4(m0 + 3u, co0 + 4u, a3h);
    sg_store4(m0 + 4u, co0, a4l); sg_store4(m0 + 4u, co0 + 4u, a4h);
    sg_store4(m0 + 5u, co0, a5l); sg_store4(m0 + 5u, co0 + 4u, a5h);
    sg_store4(m0 + 6u, co0, a6l); sg_store4(m0 + 6u, co0 + 4u, a6h);
    sg_store4(m0 + 7u, co0, a7l); sg_store4(m0 + 7u, co0 + 4u, a7h);
    sg_store4(m0 + 8u, co0, a8l); sg_store4(m0 + 8u, co0 + 4u, a8h);
    sg_store4(m0 + 9u, co0, a9l); sg_store4(m0 + 9u, co0 + 4u, a9h);
    sg_store4(m0 + 10u, co0, a10l); sg_store4(m0 + 10u, co0 + 4u, a10h);
    sg_store4(m0 + 11u, co0, a11l); sg_store4(m0 + 11u, co0 + 4u, a11h);
    sg_store4(m0 + 12u, co0, a12l); sg_store4(m0 + 12u, co0 + 4u, a12h);
    sg_store4(m0 + 13u, co0, a13l); sg_store4(m0 + 13u, co0 + 4u, a13h);
    sg_store4(m0 + 14u, co0, a14l); sg_store4(m0 + 14u, co0 + 4u, a14h);
    sg_store4(m0 + 15u, co0, a15l); sg_store4(m0 + 15u, co0 + 4u, a15h);
    sg_store4(m0 + 16u, co0, a16l); sg_store4(m0 + 16u, co0 + 4u, a16h);
    sg_store4(m0 + 17u, co0, a17l); sg_store4(m0 + 17u, co0 + 4u, a17h);
    sg_store4(m0 + 18u, co0, a18l); sg_store4(m0 + 18u, co0 + 4u, a18h);
    sg_store4(m0 + 19u, co0, a19l); sg_store4(m0 + 19u, co0 + 4u, a19h);
    sg_store4(m0 + 20u, co0, a20l); sg_store4(m0 + 20u, co0 + 4u, a20h);
    sg_store4(m0 + 21u, co0, a21l); sg_store4(m0 + 21u, co0 + 4u, a21h);
    sg_store4(m0 + 22u, co0, a22l); sg_store4(m0 + 22u, co0 + 4u, a22h);
    sg_store4(m0 + 23u, co0, a23l); sg_store4(m0 + 23u, co0 + 4u, a23h);
    sg_store4(m0 + 24u, co0, a24l); sg_store4(m0 + 24u, co0 + 4u, a24h);
    sg_store4(m0 + 25u, co0, a25l); sg_store4(m0 + 25u, co0 + 4u, a25h);
    sg_store4(m0 + 26u, co0, a26l); sg_store4(m0 + 26u, co0 + 4u, a26h);
    sg_store4(m0 + 27u, co0, a27l); sg_store4(m0 + 27u, co0 + 4u, a27h);
    sg_store4(m0 + 28u, co0, a28l); sg_store4(m0 + 28u, co0 + 4u, a28h);
    sg_store4(m0 + 29u, co0, a29l); sg_store4(m0 + 29u, co0 + 4u, a29h);
    sg_store4(m0 + 30u, co0, a30l); sg_store4(m0 + 30u, co0 + 4u, a30h);
    sg_store4(m0 + 31u, co0, a31l); sg_store4(m0 + 31u, co0 + 4u, a31h);
}

// 64 pixels x 32 channels per subgroup.
@compute @workgroup_size(WG)
fn conv_sg8_c32(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(subgroup_id) sg: u32, @builtin(subgroup_invocation_id) lane: u32) {
    // Blocks past the grid compute a clamped block and store nothing, so no lane leaves early.
    let t = min(linear_wg(wg, nwg) * (WG / 8u) + sg, p.tiles - 1u);
    let q0 = (t % p.co_tiles) * 8u + lane;
    let m0 = (t / p.co_tiles) * 64u;
    let px0 = sg_pixels(m0 + 0u, lane);
    let px1 = sg_pixels(m0 + 32u, lane);
    let live = linear_wg(wg, nwg) * (WG / 8u) + sg < p.tiles;

    var a0l = vec4<f32>(0.0); var a1l = vec4<f32>(0.0); var a2l = vec4<f32>(0.0); var a3l = vec4<f32>(0.0); var a4l = vec4<f32>(0.0); var a5l = vec4<f32>(0.0); var a6l = vec4<f32>(0.0); var a7l = vec4<f32>(0.0);
    var a8l = vec4<f32>(0.0); var a9l = vec4<f32>(0.0); var a10l = vec4<f32>(0.0); var a11l = vec4<f32>(0.0); var a12l = vec4<f32>(0.0); var a13l = vec4<f32>(0.0); var a14l = vec4<f32>(0.0); var a15l = vec4<f32>(0.0);
    var a16l = vec4<f32>(0.0); var a17l = vec4<f32>(0.0); var a18l = vec4<f32>(0.0); var a19l = vec4<f32>(0.0); var a20l = vec4<f32>(0.0); var a21l = vec4<f32>(0.0); var a22l = vec4<f32>(0.0); var a23l = vec4<f32>(0.0);
    var a24l = vec4<f32>(0.0); var a25l = vec4<f32>(0.0); var a26l = vec4<f32>(0.0); var a27l = vec4<f32>(0.0); var a28l = vec4<f32>(0.0); var a29l = vec4<f32>(0.0); var a30l = vec4<f32>(0.0); var a31l = vec4<f32>(0.0);
    var a32l = vec4<f32>(0.0); var a33l = vec4<f32>(0.0); var a34l = vec4<f32>(0.0); var a35l = vec4<f32>(0.0); var a36l = vec4<f32>(0.0); var a37l = vec4<f32>(0.0); var a38l = vec4<f32>(0.0); var a39l = vec4<f32>(0.0);
    var a40l = vec4<f32>(0.0); var a41l = vec4<f32>(0.0); var a42l = vec4<f32>(0.0); var a43l = vec4<f32>(0.0); var a44l = vec4<f32>(0.0); var a45l = vec4<f32>(0.0); var a46l = vec4<f32>(0.0); var a47l = vec4<f32>(0.0);
    var a48l = vec4<f32>(0.0); var a49l = vec4<f32>(0.0); var a50l = vec4<f32>(0.0); var a51l = vec4<f32>(0.0); var a52l = vec4<f32>(0.0); var a53l = vec4<f32>(0.0); var a54l = vec4<f32>(0.0); var a55l = vec4<f32>(0.0);
    var a56l = vec4<f32>(0.0); var a57l = vec4<f32>(0.0); var a58l = vec4<f32>(0.0); var a59l = vec4<f32>(0.0); var a60l = vec4<f32>(0.0); var a61l = vec4<f32>(0.0); var a62l = vec4<f32>(0.0); var a63l = vec4<f32>(0.0);
    let kh = sg_kh();
    let kw = sg_kw();
    for (var src = 0u; src <= HAS_X2; src++) {
        let cs = select(p.c1, p.c2, src == 1u);
        let cbase = select(0u, p.c1, src == 1u);
        for (var c = 0u; c < cs; c++) {
            for (var ky = 0u; ky < kh; ky++) {
                for (var kx = 0u; kx < kw; kx++) {
                    let k = ((cbase + c) * kh + ky) * kw + kx;
                    let w0 = sg_w4(k, q0);
                    let v0 = sg_taps(px0, src, cs, c, ky, kx);
                    let v1 = sg_taps(px1, src, cs, c, ky, kx);
                    let e0 = subgroupBroadcast(v0.x0, 0u); a0l += e0 * w0;
                    let e1 = subgroupBroadcast(v0.x0, 1u); a1l += e1 * w0;
                    let e2 = subgroupBroadcast(v0.x0, 2u); a2l += e2 * w0;
                    let e3 = subgroupBroadcast(v0.x0, 3u); a3l += e3 * w0;
                    let e4 = subgroupBroadcast(v0.x0, 4u); a4l += e4 * w0;
                    let e5 = subgroupBroadcast(v0.x0, 5u); a5l += e5 * w0;
                    let e6 = subgroupBroadcast(v0.x0, 6u); a6l += e6 * w0;
                    let e7 = subgroupBroadcast(v0.x0, 7u); a7l += e7 * w0;
                    let e8 = subgroupBroadcast(v0.x1, 0u); a8l += e8 * w0;
                    let e9 = subgroupBroadcast(v0.x1, 1u); a9l += e9 * w0;
                    let e10 = subgroupBroadcast(v0.x1, 2u); a10l += e10 * w0;
                    let e11 = subgroupBroadcast(v0.x1, 3u); a11l += e11 * w0;
                    let e12 = subgroupBroadcast(v0.x1, 4u); a12l += e12 * w0;
                    let e13 = subgroupBroadcast(v0.x1, 5u); a13l += e13 * w0;
                    let e14 = subgroupBroadcast(v0.x1, 6u); a14l += e14 * w0;
                    let e15 = subgroupBroadcast(v0.x1, 7u); a15l += e15 * w0;
                    let e16 = subgroupBroadcast(v0.x2, 0u); a16l += e16 * w0;
                    let e17 = subgroupBroadcast(v0.x2, 1u); a17l += e17 * w0;
                    let e18 = subgroupBroadcast(v0.x2, 2u); a18l += e18 * w0;
                    let e19 = subgroupBroadcast(v0.x2, 3u); a19l += e19 * w0;
                    let e20 = subgroupBroadcast(v0.x2, 4u); a20l += e20 * w0;
                    let e21 = subgroupBroadcast(v0.x2, 5u); a21l += e21 * w0;
                    let e22 = subgroupBroadcast(v0.x2, 6u); a22l += e22 * w0;
                    let e23 = subgroupBroadcast(v0.x2, 7u); a23l += e23 * w0;
                    let e24 = subgroupBroadcast(v0.x3, 0u); a24l += e24 * w0;
                    let e25 = subgroupBroadcast(v0.x3, 1u); a25l += e25 * w0;
                    let e26 = subgroupBroadcast(v0.x3, 2u); a26l += e26 * w0;
                    let e27 = subgroupBroadcast(v0.x3, 3u); a27l += e27 * w0;
                    let e28 = subgroupBroadcast(v0.x3, 4u); a28l += e28 * w0;
                    let e29 = subgroupBroadcast(v0.x3, 5u); a29l += e29 * w0;
                    let e30 = subgroupBroadcast(v0.x3, 6u); a30l += e30 * w0;
                    let e31 = subgroupBroadcast(v0.x3, 7u); a31l += e31 * w0;
                    let e32 = subgroupBroadcast(v1.x0, 0u); a32l += e32 * w0;
                    let e33 = subgroupBroadcast(v1.x0, 1u); a33l += e33 * w0;
                    let e34 = subgroupBroadcast(v1.x0, 2u); a34l += e34 * w0;
                    let e35 = subgroupBroadcast(v1.x0, 3u); a35l += e35 * w0;
                    let e36 = subgroupBroadcast(v1.x0, 4u); a36l += e36 * w0;
                    let e37 = subgroupBroadcast(v1.x0, 5u); a37l += e37 * w0;
                    let e38 = subgroupBroadcast(v1.x0, 6u); a38l += e38 * w0;
                    let e39 = subgroupBroadcast(v1.x0, 7u); a39l += e39 * w0;
                    let e40 = subgroupBroadcast(v1.x1, 0u); a40l += e40 * w0;
                    let e41 = subgroupBroadcast(v1.x1, 1u); a41l += e41 * w0;
                    let e42 = subgroupBroadcast(v1.x1, 2u); a42l += e42 * w0;
                    let e43 = subgroupBroadcast(v1.x1, 3u); a43l += e43 * w0;
                    let e44 = subgroupBroadcast(v1.x1, 4u); a44l += e44 * w0;
                    let e45 = subgroupBroadcast(v1.x1, 5u); a45l += e45 * w0;
                    let e46 = subgroupBroadcast(v1.x1, 6u); a46l += e46 * w0;
                    let e47 = subgroupBroadcast(v1.x1, 7u); a47l += e47 * w0;
                    let e48 = subgroupBroadcast(v1.x2, 0u); a48l += e48 * w0;
                    let e49 = subgroupBroadcast(v1.x2, 1u); a49l += e49 * w0;
                    let e50 = subgroupBroadcast(v1.x2, 2u); a50l += e50 * w0;
                    let e51 = subgroupBroadcast(v1.x2, 3u); a51l += e51 * w0;
                    let e52 = subgroupBroadcast(v1.x2, 4u); a52l += e52 * w0;
                    let e53 = subgroupBroadcast(v1.x2, 5u); a53l += e53 * w0;
                    let e54 = subgroupBroadcast(v1.x2, 6u); a54l += e54 * w0;
                    let e55 = subgroupBroadcast(v1.x2, 7u); a55l += e55 * w0;
                    let e56 = subgroupBroadcast(v1.x3, 0u); a56l += e56 * w0;
                    let e57 = subgroupBroadcast(v1.x3, 1u); a57l += e57 * w0;
                    let e58 = subgroupBroadcast(v1.x3, 2u); a58l += e58 * w0;
                    let e59 = subgroupBroadcast(v1.x3, 3u); a59l += e59 * w0;
                    let e60 = subgroupBroadcast(v1.x3, 4u); a60l += e60 * w0;
                    let e61 = subgroupBroadcast(v1.x3, 5u); a61l += e61 * w0;
                    let e62 = subgroupBroadcast(v1.x3, 6u); a62l += e62 * w0;
                    let e63 = subgroupBroadcast(v1.x3, 7u); a63l += e63 * w0;
                }
            }
        }
    }
    if (!live) { return; }
    let co0 = q0 * 4u;
    sg_store4(m0 + 0u, co0, a0l);
    sg_store4(m0 + 1u, co0, a1l);
    sg_store4(m0 + 2u, co0, a2l);
    sg_store4(m0 + 3u, co0, a3l);
    sg_store4(m0 + 4u, co0, a4l);
    sg_store4(m0 + 5u, co0, a5l);
    sg_store4(m0 + 6u, co0, a6l);
    sg_store4(m0 + 7u, co0, a7l);
    sg_store4(m0 + 8u, co0, a8l);
    sg_store4(m0 + 9u, co0, a9l);
    sg_store4(m0 + 10u, co0, a10l);
    sg_store4(m0 + 11u, co0, a11l);
    sg_store4(m0 + 12u, co0, a12l);
    sg_store4(m0 + 13u, co0, a13l);
    sg_store4(m0 + 14u, co0, a14l);
    sg_store4(m0 + 15u, co0, a15l);
    sg_store4(m0 + 16u, co0, a16l);
    sg_store4(m0 + 17u, co0, a17l);
    sg_store4(m0 + 18u, co0, a18l);
    sg_store4(m0 + 19u, co0, a19l);
    sg_store4(m0 + 20u, co0, a20l);
    sg_store4(m0 + 21u, co0, a21l);
    sg_store4(m0 + 22u, co0, a22l);
    sg_store4(m0 + 23u, co0, a23l);
    sg_store4(m0 + 24u, co0, a24l);
    sg_store4(m0 + 25u, co0, a25l);
    sg_store4(m0 + 26u, co0, a26l);
    sg_store4(m0 + 27u, co0, a27l);
    sg_store4(m0 + 28u, co0, a28l);
    sg_store4(m0 + 29u, co0, a29l);
    sg_store4(m0 + 30u, co0, a30l);
    sg_store4(m0 + 31u, co0, a31l);
    sg_store4(m0 + 32u, co0, a32l);
    sg_store4(m0 + 33u, co0, a33l);
    sg_store4(m0 + 34u, co0, a34l);
    sg_store4(m0 + 35u, co0, a35l);
    sg_store4(m0 + 36u, co0, a36l);
    sg_store4(m0 + 37u, co0, a37l);
    sg_store4(m0 + 38u, co0, a38l);
    sg_store4(m0 + 39u, co0, a39l);
    sg_store4(m0 + 40u, co0, a40l);
    sg_store4(m0 + 41u, co0, a41l);
    sg_store4(m0 + 42u, co0, a42l);
    sg_store4(m0 + 43u, co0, a43l);
    sg_store4(m0 + 44u, co0, a44l);
    sg_store4(m0 + 45u, co0, a45l);
    sg_store4(m0 + 46u, co0, a46l);
    sg_store4(m0 + 47u, co0, a47l);
    sg_store4(m0 + 48u, co0, a48l);
    sg_store4(m0 + 49u, co0, a49l);
    sg_store4(m0 + 50u, co0, a50l);
    sg_store4(m0 + 51u, co0, a51l);
    sg_store4(m0 + 52u, co0, a52l);
    sg_store4(m0 + 53u, co0, a53l);
    sg_store4(m0 + 54u, co0, a54l);
    sg_store4(m0 + 55u, co0, a55l);
    sg_store4(m0 + 56u, co0, a56l);
    sg_store4(m0 + 57u, co0, a57l);
    sg_store4(m0 + 58u, co0, a58l);
    sg_store4(m0 + 59u, co0, a59l);
    sg_store4(m0 + 60u, co0, a60l);
    sg_store4(m0 + 61u, co0, a61l);
    sg_store4(m0 + 62u, co0, a62l);
    sg_store4(m0 + 63u, co0, a63l);
}
