// conv2d's 64-pixel x 32-channel subgroup block for 32-channel layers; see conv_sg.wgsl.

#include "conv_sg_common.wgsl"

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
    // One store loop instead of one inlined epilogue per accumulator (inlined, the epilogue made
    // the pipeline several times slower to create). Each iteration stores the first accumulator
    // row and shifts the others down one: a private array indexed by the loop counter instead
    // costs lavapipe seconds of LLVM time per pipeline (6.4 s against 0.5 s for conv_sg8).
    let rows = min(64u, p.n * p.ho * p.wo - m0);
    for (var i = 0u; i < rows; i++) {
        sg_store4(m0 + i, co0, a0l);
        a0l = a1l; a1l = a2l; a2l = a3l; a3l = a4l; a4l = a5l; a5l = a6l; a6l = a7l; a7l = a8l;
        a8l = a9l; a9l = a10l; a10l = a11l; a11l = a12l; a12l = a13l; a13l = a14l; a14l = a15l;
        a15l = a16l; a16l = a17l; a17l = a18l; a18l = a19l; a19l = a20l; a20l = a21l; a21l = a22l;
        a22l = a23l; a23l = a24l; a24l = a25l; a25l = a26l; a26l = a27l; a27l = a28l; a28l = a29l;
        a29l = a30l; a30l = a31l; a31l = a32l; a32l = a33l; a33l = a34l; a34l = a35l; a35l = a36l;
        a36l = a37l; a37l = a38l; a38l = a39l; a39l = a40l; a40l = a41l; a41l = a42l; a42l = a43l;
        a43l = a44l; a44l = a45l; a45l = a46l; a46l = a47l; a47l = a48l; a48l = a49l; a49l = a50l;
        a50l = a51l; a51l = a52l; a52l = a53l; a53l = a54l; a54l = a55l; a55l = a56l; a56l = a57l;
        a57l = a58l; a58l = a59l; a59l = a60l; a60l = a61l; a61l = a62l; a62l = a63l;
    }
}
