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
// This file holds conv_sg8; conv_sg32.wgsl holds conv_sg8_c32 (see conv_sg_common.wgsl for why).

#include "conv_sg_common.wgsl"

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
    // One store loop instead of one inlined epilogue per accumulator (inlined, the epilogue made
    // the pipeline several times slower to create). Each iteration stores the first accumulator
    // row and shifts the others down one: a private array indexed by the loop counter instead
    // costs lavapipe seconds of LLVM time per pipeline (6.4 s against 0.5 s for conv_sg8).
    let rows = min(32u, p.n * p.ho * p.wo - m0);
    for (var i = 0u; i < rows; i++) {
        sg_store4(m0 + i, co0, a0l);
        sg_store4(m0 + i, co0 + 4u, a0h);
        a0l = a1l; a0h = a1h; a1l = a2l; a1h = a2h; a2l = a3l; a2h = a3h; a3l = a4l; a3h = a4h;
        a4l = a5l; a4h = a5h; a5l = a6l; a5h = a6h; a6l = a7l; a6h = a7h; a7l = a8l; a7h = a8h;
        a8l = a9l; a8h = a9h; a9l = a10l; a9h = a10h; a10l = a11l; a10h = a11h; a11l = a12l;
        a11h = a12h; a12l = a13l; a12h = a13h; a13l = a14l; a13h = a14h; a14l = a15l; a14h = a15h;
        a15l = a16l; a15h = a16h; a16l = a17l; a16h = a17h; a17l = a18l; a17h = a18h; a18l = a19l;
        a18h = a19h; a19l = a20l; a19h = a20h; a20l = a21l; a20h = a21h; a21l = a22l; a21h = a22h;
        a22l = a23l; a22h = a23h; a23l = a24l; a23h = a24h; a24l = a25l; a24h = a25h; a25l = a26l;
        a25h = a26h; a26l = a27l; a26h = a27h; a27l = a28l; a27h = a28h; a28l = a29l; a28h = a29h;
        a29l = a30l; a29h = a30h; a30l = a31l; a30h = a31h;
    }
}
