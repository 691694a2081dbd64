// Batched matmul for adapters whose subgroups are exactly 8 lanes: the same op, bindings and
// uniform as matmul.wgsl (from matmul_common.wgsl); a separate file because a module that uses
// subgroup builtins does not compile on devices without them.

#include "matmul_common.wgsl"

// On CPU Vulkan each storage load is a loop over the SIMD lanes, while `subgroupBroadcast` from a
// constant lane is one extract and splat. So one subgroup computes a 32x64 block: lane l owns its
// columns 8l..8l+7 (two quads of b it loads itself) across all 32 rows, and a's 32 rows are loaded
// once per subgroup, four vec4 per lane, and broadcast to every lane. Per 4-deep K step a lane does
// 32 x 8 x 4 FMAs for 12 vec4 loads (mm_v8: 8 x 8 x 4 for 16). The plan picks it only where
// subgroups are exactly 8 lanes and, as for mm_v8, every quad is aligned; the lanes' blocks are
// written longhand because a broadcast's lane must be a constant. Rows and columns past the matrix
// are clamped on load and skipped on store, so all lanes stay active for the broadcasts.

// Subgroups across column blocks (the workgroup holds WG / 8 of them).
override SG_X: u32 = 4u;

// The four vec4 this lane loads of a's rows r0..r0+31 at K step k: column g is row
// r0 + 8 g + lane (k..k+3); transposed (stored [K, M]), column t is rows r0 + 4 lane.. at k + t.
fn sg_a(base: u32, r0: u32, k: u32, lane: u32) -> mat4x4<f32> {
    if (TRANS_A) {
        let q = base + min(r0 + 4u * lane, p.m - 4u) + k * p.m;
        return mat4x4<f32>(a_vec4(q), a_vec4(q + p.m), a_vec4(q + 2u * p.m), a_vec4(q + 3u * p.m));
    }
    let last = p.m - 1u;
    let r = base + k;
    return mat4x4<f32>(a_vec4(r + min(r0 + lane, last) * p.k),
                       a_vec4(r + min(r0 + 8u + lane, last) * p.k),
                       a_vec4(r + min(r0 + 16u + lane, last) * p.k),
                       a_vec4(r + min(r0 + 24u + lane, last) * p.k));
}

// Column t is b[k + t, j..j+3], so `sg_b(..) * a_row` is a row's update of that quad.
fn sg_b(base: u32, k: u32, j: u32) -> mat4x4<f32> {
    if (TRANS_B) {
        let last = p.n - 1u;
        let r = base + k;
        return transpose(mat4x4<f32>(b_vec4(r + min(j, last) * p.k),
                                     b_vec4(r + min(j + 1u, last) * p.k),
                                     b_vec4(r + min(j + 2u, last) * p.k),
                                     b_vec4(r + min(j + 3u, last) * p.k)));
    }
    let q = base + min(j, p.n - 4u) + k * p.n;
    return mat4x4<f32>(b_vec4(q), b_vec4(q + p.n), b_vec4(q + 2u * p.n), b_vec4(q + 3u * p.n));
}

fn bias_at(j: u32) -> f32 {
    if (HAS_BIAS) { return f32(bias[min(j, p.n - 1u)]); }
    return 0.0;
}

struct Quads2 {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

// The bias of this lane's eight columns, loaded once for all rows.
fn sg_bias(j: u32) -> Quads2 {
    return Quads2(vec4<f32>(bias_at(j), bias_at(j + 1u), bias_at(j + 2u), bias_at(j + 3u)),
                  vec4<f32>(bias_at(j + 4u), bias_at(j + 5u), bias_at(j + 6u), bias_at(j + 7u)));
}

// Row i, columns j..j+7 through the epilogue, element by element (any N).
fn sg_store_row(cbase: u32, i: u32, j: u32, lo: vec4<f32>, hi: vec4<f32>, b8: Quads2) {
    if (i >= p.m) { return; }
    let o = cbase + i * p.n;
    var v = array<vec4<f32>, 2>(p.alpha * lo + b8.lo, p.alpha * hi + b8.hi);
    for (var s = 0u; s < 8u; s++) {
        if (j + s < p.n) { c[o + j + s] = elem(activate(v[s / 4u][s % 4u])); }
    }
}

@compute @workgroup_size(WG)
fn mm_sg8(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(subgroup_id) sg: u32, @builtin(subgroup_invocation_id) lane: u32) {
    // Uniform per workgroup, so the broadcasts below stay in uniform control flow.
    let w = linear_wg(wg, nwg);
    let tiles = p.tiles_n * p.tiles_m;
    if (w >= tiles * p.batch) { return; }
    let bi = w / tiles;
    let tn = w % tiles % p.tiles_n;
    let tm = w % tiles / p.tiles_n;
    let r0 = (tm * (WG / 8u / SG_X) + sg / SG_X) * 32u;
    let j0 = (tn * SG_X + sg % SG_X) * 64u + 8u * lane;
    let off = batch_offsets(bi);

    var c0l = vec4<f32>(0.0); var c0h = vec4<f32>(0.0); var c1l = vec4<f32>(0.0); var c1h = vec4<f32>(0.0);
    var c2l = vec4<f32>(0.0); var c2h = vec4<f32>(0.0); var c3l = vec4<f32>(0.0); var c3h = vec4<f32>(0.0);
    var c4l = vec4<f32>(0.0); var c4h = vec4<f32>(0.0); var c5l = vec4<f32>(0.0); var c5h = vec4<f32>(0.0);
    var c6l = vec4<f32>(0.0); var c6h = vec4<f32>(0.0); var c7l = vec4<f32>(0.0); var c7h = vec4<f32>(0.0);
    var c8l = vec4<f32>(0.0); var c8h = vec4<f32>(0.0); var c9l = vec4<f32>(0.0); var c9h = vec4<f32>(0.0);
    var c10l = vec4<f32>(0.0); var c10h = vec4<f32>(0.0); var c11l = vec4<f32>(0.0); var c11h = vec4<f32>(0.0);
    var c12l = vec4<f32>(0.0); var c12h = vec4<f32>(0.0); var c13l = vec4<f32>(0.0); var c13h = vec4<f32>(0.0);
    var c14l = vec4<f32>(0.0); var c14h = vec4<f32>(0.0); var c15l = vec4<f32>(0.0); var c15h = vec4<f32>(0.0);
    var c16l = vec4<f32>(0.0); var c16h = vec4<f32>(0.0); var c17l = vec4<f32>(0.0); var c17h = vec4<f32>(0.0);
    var c18l = vec4<f32>(0.0); var c18h = vec4<f32>(0.0); var c19l = vec4<f32>(0.0); var c19h = vec4<f32>(0.0);
    var c20l = vec4<f32>(0.0); var c20h = vec4<f32>(0.0); var c21l = vec4<f32>(0.0); var c21h = vec4<f32>(0.0);
    var c22l = vec4<f32>(0.0); var c22h = vec4<f32>(0.0); var c23l = vec4<f32>(0.0); var c23h = vec4<f32>(0.0);
    var c24l = vec4<f32>(0.0); var c24h = vec4<f32>(0.0); var c25l = vec4<f32>(0.0); var c25h = vec4<f32>(0.0);
    var c26l = vec4<f32>(0.0); var c26h = vec4<f32>(0.0); var c27l = vec4<f32>(0.0); var c27h = vec4<f32>(0.0);
    var c28l = vec4<f32>(0.0); var c28h = vec4<f32>(0.0); var c29l = vec4<f32>(0.0); var c29h = vec4<f32>(0.0);
    var c30l = vec4<f32>(0.0); var c30h = vec4<f32>(0.0); var c31l = vec4<f32>(0.0); var c31h = vec4<f32>(0.0);
    var q: mat4x4<f32>;
    for (var k = 0u; k < p.k; k += 4u) {
        let x = sg_a(off.x, r0, k, lane);
        let bl = sg_b(off.y, k, j0);
        let bh = sg_b(off.y, k, j0 + 4u);
        // rows 0..3
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 0u), subgroupBroadcast(x[1], 0u),
                                      subgroupBroadcast(x[2], 0u), subgroupBroadcast(x[3], 0u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[0], 0u), subgroupBroadcast(x[0], 1u),
                            subgroupBroadcast(x[0], 2u), subgroupBroadcast(x[0], 3u));
        }
        c0l += bl * q[0]; c0h += bh * q[0];
        c1l += bl * q[1]; c1h += bh * q[1];
        c2l += bl * q[2]; c2h += bh * q[2];
        c3l += bl * q[3]; c3h += bh * q[3];
        // rows 4..7
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 1u), subgroupBroadcast(x[1], 1u),
                                      subgroupBroadcast(x[2], 1u), subgroupBroadcast(x[3], 1u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[0], 4u), subgroupBroadcast(x[0], 5u),
                            subgroupBroadcast(x[0], 6u), subgroupBroadcast(x[0], 7u));
        }
        c4l += bl * q[0]; c4h += bh * q[0];
        c5l += bl * q[1]; c5h += bh * q[1];
        c6l += bl * q[2]; c6h += bh * q[2];
        c7l += bl * q[3]; c7h += bh * q[3];
        // rows 8..11
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 2u), subgroupBroadcast(x[1], 2u),
                                      subgroupBroadcast(x[2], 2u), subgroupBroadcast(x[3], 2u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[1], 0u), subgroupBroadcast(x[1], 1u),
                            subgroupBroadcast(x[1], 2u), subgroupBroadcast(x[1], 3u));
        }
        c8l += bl * q[0]; c8h += bh * q[0];
        c9l += bl * q[1]; c9h += bh * q[1];
        c10l += bl * q[2]; c10h += bh * q[2];
        c11l += bl * q[3]; c11h += bh * q[3];
        // rows 12..15
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 3u), subgroupBroadcast(x[1], 3u),
                                      subgroupBroadcast(x[2], 3u), subgroupBroadcast(x[3], 3u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[1], 4u), subgroupBroadcast(x[1], 5u),
                            subgroupBroadcast(x[1], 6u), subgroupBroadcast(x[1], 7u));
        }
        c12l += bl * q[0]; c12h += bh * q[0];
        c13l += bl * q[1]; c13h += bh * q[1];
        c14l += bl * q[2]; c14h += bh * q[2];
        c15l += bl * q[3]; c15h += bh * q[3];
        // rows 16..19
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 4u), subgroupBroadcast(x[1], 4u),
                                      subgroupBroadcast(x[2], 4u), subgroupBroadcast(x[3], 4u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[2], 0u), subgroupBroadcast(x[2], 1u),
                            subgroupBroadcast(x[2], 2u), subgroupBroadcast(x[2], 3u));
        }
        c16l += bl * q[0]; c16h += bh * q[0];
        c17l += bl * q[1]; c17h += bh * q[1];
        c18l += bl * q[2]; c18h += bh * q[2];
        c19l += bl * q[3]; c19h += bh * q[3];
        // rows 20..23
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 5u), subgroupBroadcast(x[1], 5u),
                                      subgroupBroadcast(x[2], 5u), subgroupBroadcast(x[3], 5u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[2], 4u), subgroupBroadcast(x[2], 5u),
                            subgroupBroadcast(x[2], 6u), subgroupBroadcast(x[2], 7u));
        }
        c20l += bl * q[0]; c20h += bh * q[0];
        c21l += bl * q[1]; c21h += bh * q[1];
        c22l += bl * q[2]; c22h += bh * q[2];
        c23l += bl * q[3]; c23h += bh * q[3];
        // rows 24..27
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 6u), subgroupBroadcast(x[1], 6u),
                                      subgroupBroadcast(x[2], 6u), subgroupBroadcast(x[3], 6u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[3], 0u), subgroupBroadcast(x[3], 1u),
                            subgroupBroadcast(x[3], 2u), subgroupBroadcast(x[3], 3u));
        }
        c24l += bl * q[0]; c24h += bh * q[0];
        c25l += bl * q[1]; c25h += bh * q[1];
        c26l += bl * q[2]; c26h += bh * q[2];
        c27l += bl * q[3]; c27h += bh * q[3];
        // rows 28..31
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 7u), subgroupBroadcast(x[1], 7u),
                                      subgroupBroadcast(x[2], 7u), subgroupBroadcast(x[3], 7u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[3], 4u), subgroupBroadcast(x[3], 5u),
                            subgroupBroadcast(x[3], 6u), subgroupBroadcast(x[3], 7u));
        }
        c28l += bl * q[0]; c28h += bh * q[0];
        c29l += bl * q[1]; c29h += bh * q[1];
        c30l += bl * q[2]; c30h += bh * q[2];
        c31l += bl * q[3]; c31h += bh * q[3];
    }

    let cb = bi * p.m * p.n;
    let b8 = sg_bias(j0);
    // One store loop instead of 32 inlined epilogues (activation switch included): inlined, they
    // made creating this pipeline several times slower on lavapipe. Each iteration stores the
    // first row and shifts the others down one: a private array indexed by the loop counter
    // instead costs lavapipe seconds of LLVM time per pipeline.
    let rows = min(32u, p.m - min(r0, p.m));
    for (var i = 0u; i < rows; i++) {
        sg_store_row(cb, r0 + i, j0, c0l, c0h, b8);
        c0l = c1l; c0h = c1h; c1l = c2l; c1h = c2h; c2l = c3l; c2h = c3h; c3l = c4l; c3h = c4h;
        c4l = c5l; c4h = c5h; c5l = c6l; c5h = c6h; c6l = c7l; c6h = c7h; c7l = c8l; c7h = c8h;
        c8l = c9l; c8h = c9h; c9l = c10l; c9h = c10h; c10l = c11l; c10h = c11h; c11l = c12l;
        c11h = c12h; c12l = c13l; c12h = c13h; c13l = c14l; c13h = c14h; c14l = c15l; c14h = c15h;
        c15l = c16l; c15h = c16h; c16l = c17l; c16h = c17h; c17l = c18l; c17h = c18h; c18l = c19l;
        c18h = c19h; c19l = c20l; c19h = c20h; c20l = c21l; c20h = c21h; c21l = c22l; c21h = c22h;
        c22l = c23l; c22h = c23h; c23l = c24l; c23h = c24h; c24l = c25l; c24h = c25h; c25l = c26l;
        c25h = c26h; c26l = c27l; c26h = c27h; c27l = c28l; c27h = c28h; c28l = c29l; c28h = c29h;
        c29l = c30l; c29h = c30h; c30l = c31l; c30h = c31h;
    }
}

// 64 rows x 64 columns per subgroup: the same lane layout and per-element arithmetic as mm_sg8
// (so either gives bit-identical results), with a's rows loaded as two 32-row groups. Each b
// quad a lane loads now feeds 64 rows instead of 32: 1.36-1.4x mm_sg8's rate on lavapipe at 1024
// and at the Winograd GEMMs' [4608, 256] x 128 (session 20, lab A/B). Larger blocks lose again (a
// 128-row block at 4-deep K steps ran at 0.75x mm_sg8: the 512 accumulators overflow L1), and
// LLVM keeps no private array in registers, hence the names.
@compute @workgroup_size(WG)
fn mm_sg8_r64(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(subgroup_id) sg: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let w = linear_wg(wg, nwg);
    let tiles = p.tiles_n * p.tiles_m;
    if (w >= tiles * p.batch) { return; }
    let bi = w / tiles;
    let tn = w % tiles % p.tiles_n;
    let tm = w % tiles / p.tiles_n;
    let r0 = (tm * (WG / 8u / SG_X) + sg / SG_X) * 64u;
    let j0 = (tn * SG_X + sg % SG_X) * 64u + 8u * lane;
    let off = batch_offsets(bi);

    var c0l = vec4<f32>(0.0); var c0h = vec4<f32>(0.0); var c1l = vec4<f32>(0.0); var c1h = vec4<f32>(0.0);
    var c2l = vec4<f32>(0.0); var c2h = vec4<f32>(0.0); var c3l = vec4<f32>(0.0); var c3h = vec4<f32>(0.0);
    var c4l = vec4<f32>(0.0); var c4h = vec4<f32>(0.0); var c5l = vec4<f32>(0.0); var c5h = vec4<f32>(0.0);
    var c6l = vec4<f32>(0.0); var c6h = vec4<f32>(0.0); var c7l = vec4<f32>(0.0); var c7h = vec4<f32>(0.0);
    var c8l = vec4<f32>(0.0); var c8h = vec4<f32>(0.0); var c9l = vec4<f32>(0.0); var c9h = vec4<f32>(0.0);
    var c10l = vec4<f32>(0.0); var c10h = vec4<f32>(0.0); var c11l = vec4<f32>(0.0); var c11h = vec4<f32>(0.0);
    var c12l = vec4<f32>(0.0); var c12h = vec4<f32>(0.0); var c13l = vec4<f32>(0.0); var c13h = vec4<f32>(0.0);
    var c14l = vec4<f32>(0.0); var c14h = vec4<f32>(0.0); var c15l = vec4<f32>(0.0); var c15h = vec4<f32>(0.0);
    var c16l = vec4<f32>(0.0); var c16h = vec4<f32>(0.0); var c17l = vec4<f32>(0.0); var c17h = vec4<f32>(0.0);
    var c18l = vec4<f32>(0.0); var c18h = vec4<f32>(0.0); var c19l = vec4<f32>(0.0); var c19h = vec4<f32>(0.0);
    var c20l = vec4<f32>(0.0); var c20h = vec4<f32>(0.0); var c21l = vec4<f32>(0.0); var c21h = vec4<f32>(0.0);
    var c22l = vec4<f32>(0.0); var c22h = vec4<f32>(0.0); var c23l = vec4<f32>(0.0); var c23h = vec4<f32>(0.0);
    var c24l = vec4<f32>(0.0); var c24h = vec4<f32>(0.0); var c25l = vec4<f32>(0.0); var c25h = vec4<f32>(0.0);
    var c26l = vec4<f32>(0.0); var c26h = vec4<f32>(0.0); var c27l = vec4<f32>(0.0); var c27h = vec4<f32>(0.0);
    var c28l = vec4<f32>(0.0); var c28h = vec4<f32>(0.0); var c29l = vec4<f32>(0.0); var c29h = vec4<f32>(0.0);
    var c30l = vec4<f32>(0.0); var c30h = vec4<f32>(0.0); var c31l = vec4<f32>(0.0); var c31h = vec4<f32>(0.0);
    var c32l = vec4<f32>(0.0); var c32h = vec4<f32>(0.0); var c33l = vec4<f32>(0.0); var c33h = vec4<f32>(0.0);
    var c34l = vec4<f32>(0.0); var c34h = vec4<f32>(0.0); var c35l = vec4<f32>(0.0); var c35h = vec4<f32>(0.0);
    var c36l = vec4<f32>(0.0); var c36h = vec4<f32>(0.0); var c37l = vec4<f32>(0.0); var c37h = vec4<f32>(0.0);
    var c38l = vec4<f32>(0.0); var c38h = vec4<f32>(0.0); var c39l = vec4<f32>(0.0); var c39h = vec4<f32>(0.0);
    var c40l = vec4<f32>(0.0); var c40h = vec4<f32>(0.0); var c41l = vec4<f32>(0.0); var c41h = vec4<f32>(0.0);
    var c42l = vec4<f32>(0.0); var c42h = vec4<f32>(0.0); var c43l = vec4<f32>(0.0); var c43h = vec4<f32>(0.0);
    var c44l = vec4<f32>(0.0); var c44h = vec4<f32>(0.0); var c45l = vec4<f32>(0.0); var c45h = vec4<f32>(0.0);
    var c46l = vec4<f32>(0.0); var c46h = vec4<f32>(0.0); var c47l = vec4<f32>(0.0); var c47h = vec4<f32>(0.0);
    var c48l = vec4<f32>(0.0); var c48h = vec4<f32>(0.0); var c49l = vec4<f32>(0.0); var c49h = vec4<f32>(0.0);
    var c50l = vec4<f32>(0.0); var c50h = vec4<f32>(0.0); var c51l = vec4<f32>(0.0); var c51h = vec4<f32>(0.0);
    var c52l = vec4<f32>(0.0); var c52h = vec4<f32>(0.0); var c53l = vec4<f32>(0.0); var c53h = vec4<f32>(0.0);
    var c54l = vec4<f32>(0.0); var c54h = vec4<f32>(0.0); var c55l = vec4<f32>(0.0); var c55h = vec4<f32>(0.0);
    var c56l = vec4<f32>(0.0); var c56h = vec4<f32>(0.0); var c57l = vec4<f32>(0.0); var c57h = vec4<f32>(0.0);
    var c58l = vec4<f32>(0.0); var c58h = vec4<f32>(0.0); var c59l = vec4<f32>(0.0); var c59h = vec4<f32>(0.0);
    var c60l = vec4<f32>(0.0); var c60h = vec4<f32>(0.0); var c61l = vec4<f32>(0.0); var c61h = vec4<f32>(0.0);
    var c62l = vec4<f32>(0.0); var c62h = vec4<f32>(0.0); var c63l = vec4<f32>(0.0); var c63h = vec4<f32>(0.0);
    var q: mat4x4<f32>;
    for (var k = 0u; k < p.k; k += 4u) {
        let x = sg_a(off.x, r0, k, lane);
        let y = sg_a(off.x, r0 + 32u, k, lane);
        let bl = sg_b(off.y, k, j0);
        let bh = sg_b(off.y, k, j0 + 4u);
        // rows 0..3
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 0u), subgroupBroadcast(x[1], 0u),
                                      subgroupBroadcast(x[2], 0u), subgroupBroadcast(x[3], 0u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[0], 0u), subgroupBroadcast(x[0], 1u),
                            subgroupBroadcast(x[0], 2u), subgroupBroadcast(x[0], 3u));
        }
        c0l += bl * q[0]; c0h += bh * q[0];
        c1l += bl * q[1]; c1h += bh * q[1];
        c2l += bl * q[2]; c2h += bh * q[2];
        c3l += bl * q[3]; c3h += bh * q[3];
        // rows 4..7
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 1u), subgroupBroadcast(x[1], 1u),
                                      subgroupBroadcast(x[2], 1u), subgroupBroadcast(x[3], 1u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[0], 4u), subgroupBroadcast(x[0], 5u),
                            subgroupBroadcast(x[0], 6u), subgroupBroadcast(x[0], 7u));
        }
        c4l += bl * q[0]; c4h += bh * q[0];
        c5l += bl * q[1]; c5h += bh * q[1];
        c6l += bl * q[2]; c6h += bh * q[2];
        c7l += bl * q[3]; c7h += bh * q[3];
        // rows 8..11
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 2u), subgroupBroadcast(x[1], 2u),
                                      subgroupBroadcast(x[2], 2u), subgroupBroadcast(x[3], 2u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[1], 0u), subgroupBroadcast(x[1], 1u),
                            subgroupBroadcast(x[1], 2u), subgroupBroadcast(x[1], 3u));
        }
        c8l += bl * q[0]; c8h += bh * q[0];
        c9l += bl * q[1]; c9h += bh * q[1];
        c10l += bl * q[2]; c10h += bh * q[2];
        c11l += bl * q[3]; c11h += bh * q[3];
        // rows 12..15
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 3u), subgroupBroadcast(x[1], 3u),
                                      subgroupBroadcast(x[2], 3u), subgroupBroadcast(x[3], 3u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[1], 4u), subgroupBroadcast(x[1], 5u),
                            subgroupBroadcast(x[1], 6u), subgroupBroadcast(x[1], 7u));
        }
        c12l += bl * q[0]; c12h += bh * q[0];
        c13l += bl * q[1]; c13h += bh * q[1];
        c14l += bl * q[2]; c14h += bh * q[2];
        c15l += bl * q[3]; c15h += bh * q[3];
        // rows 16..19
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 4u), subgroupBroadcast(x[1], 4u),
                                      subgroupBroadcast(x[2], 4u), subgroupBroadcast(x[3], 4u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[2], 0u), subgroupBroadcast(x[2], 1u),
                            subgroupBroadcast(x[2], 2u), subgroupBroadcast(x[2], 3u));
        }
        c16l += bl * q[0]; c16h += bh * q[0];
        c17l += bl * q[1]; c17h += bh * q[1];
        c18l += bl * q[2]; c18h += bh * q[2];
        c19l += bl * q[3]; c19h += bh * q[3];
        // rows 20..23
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 5u), subgroupBroadcast(x[1], 5u),
                                      subgroupBroadcast(x[2], 5u), subgroupBroadcast(x[3], 5u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[2], 4u), subgroupBroadcast(x[2], 5u),
                            subgroupBroadcast(x[2], 6u), subgroupBroadcast(x[2], 7u));
        }
        c20l += bl * q[0]; c20h += bh * q[0];
        c21l += bl * q[1]; c21h += bh * q[1];
        c22l += bl * q[2]; c22h += bh * q[2];
        c23l += bl * q[3]; c23h += bh * q[3];
        // rows 24..27
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 6u), subgroupBroadcast(x[1], 6u),
                                      subgroupBroadcast(x[2], 6u), subgroupBroadcast(x[3], 6u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[3], 0u), subgroupBroadcast(x[3], 1u),
                            subgroupBroadcast(x[3], 2u), subgroupBroadcast(x[3], 3u));
        }
        c24l += bl * q[0]; c24h += bh * q[0];
        c25l += bl * q[1]; c25h += bh * q[1];
        c26l += bl * q[2]; c26h += bh * q[2];
        c27l += bl * q[3]; c27h += bh * q[3];
        // rows 28..31
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(x[0], 7u), subgroupBroadcast(x[1], 7u),
                                      subgroupBroadcast(x[2], 7u), subgroupBroadcast(x[3], 7u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(x[3], 4u), subgroupBroadcast(x[3], 5u),
                            subgroupBroadcast(x[3], 6u), subgroupBroadcast(x[3], 7u));
        }
        c28l += bl * q[0]; c28h += bh * q[0];
        c29l += bl * q[1]; c29h += bh * q[1];
        c30l += bl * q[2]; c30h += bh * q[2];
        c31l += bl * q[3]; c31h += bh * q[3];
        // rows 32..35
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 0u), subgroupBroadcast(y[1], 0u),
                                      subgroupBroadcast(y[2], 0u), subgroupBroadcast(y[3], 0u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[0], 0u), subgroupBroadcast(y[0], 1u),
                            subgroupBroadcast(y[0], 2u), subgroupBroadcast(y[0], 3u));
        }
        c32l += bl * q[0]; c32h += bh * q[0];
        c33l += bl * q[1]; c33h += bh * q[1];
        c34l += bl * q[2]; c34h += bh * q[2];
        c35l += bl * q[3]; c35h += bh * q[3];
        // rows 36..39
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 1u), subgroupBroadcast(y[1], 1u),
                                      subgroupBroadcast(y[2], 1u), subgroupBroadcast(y[3], 1u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[0], 4u), subgroupBroadcast(y[0], 5u),
                            subgroupBroadcast(y[0], 6u), subgroupBroadcast(y[0], 7u));
        }
        c36l += bl * q[0]; c36h += bh * q[0];
        c37l += bl * q[1]; c37h += bh * q[1];
        c38l += bl * q[2]; c38h += bh * q[2];
        c39l += bl * q[3]; c39h += bh * q[3];
        // rows 40..43
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 2u), subgroupBroadcast(y[1], 2u),
                                      subgroupBroadcast(y[2], 2u), subgroupBroadcast(y[3], 2u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[1], 0u), subgroupBroadcast(y[1], 1u),
                            subgroupBroadcast(y[1], 2u), subgroupBroadcast(y[1], 3u));
        }
        c40l += bl * q[0]; c40h += bh * q[0];
        c41l += bl * q[1]; c41h += bh * q[1];
        c42l += bl * q[2]; c42h += bh * q[2];
        c43l += bl * q[3]; c43h += bh * q[3];
        // rows 44..47
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 3u), subgroupBroadcast(y[1], 3u),
                                      subgroupBroadcast(y[2], 3u), subgroupBroadcast(y[3], 3u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[1], 4u), subgroupBroadcast(y[1], 5u),
                            subgroupBroadcast(y[1], 6u), subgroupBroadcast(y[1], 7u));
        }
        c44l += bl * q[0]; c44h += bh * q[0];
        c45l += bl * q[1]; c45h += bh * q[1];
        c46l += bl * q[2]; c46h += bh * q[2];
        c47l += bl * q[3]; c47h += bh * q[3];
        // rows 48..51
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 4u), subgroupBroadcast(y[1], 4u),
                                      subgroupBroadcast(y[2], 4u), subgroupBroadcast(y[3], 4u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[2], 0u), subgroupBroadcast(y[2], 1u),
                            subgroupBroadcast(y[2], 2u), subgroupBroadcast(y[2], 3u));
        }
        c48l += bl * q[0]; c48h += bh * q[0];
        c49l += bl * q[1]; c49h += bh * q[1];
        c50l += bl * q[2]; c50h += bh * q[2];
        c51l += bl * q[3]; c51h += bh * q[3];
        // rows 52..55
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 5u), subgroupBroadcast(y[1], 5u),
                                      subgroupBroadcast(y[2], 5u), subgroupBroadcast(y[3], 5u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[2], 4u), subgroupBroadcast(y[2], 5u),
                            subgroupBroadcast(y[2], 6u), subgroupBroadcast(y[2], 7u));
        }
        c52l += bl * q[0]; c52h += bh * q[0];
        c53l += bl * q[1]; c53h += bh * q[1];
        c54l += bl * q[2]; c54h += bh * q[2];
        c55l += bl * q[3]; c55h += bh * q[3];
        // rows 56..59
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 6u), subgroupBroadcast(y[1], 6u),
                                      subgroupBroadcast(y[2], 6u), subgroupBroadcast(y[3], 6u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[3], 0u), subgroupBroadcast(y[3], 1u),
                            subgroupBroadcast(y[3], 2u), subgroupBroadcast(y[3], 3u));
        }
        c56l += bl * q[0]; c56h += bh * q[0];
        c57l += bl * q[1]; c57h += bh * q[1];
        c58l += bl * q[2]; c58h += bh * q[2];
        c59l += bl * q[3]; c59h += bh * q[3];
        // rows 60..63
        if (TRANS_A) {
            q = transpose(mat4x4<f32>(subgroupBroadcast(y[0], 7u), subgroupBroadcast(y[1], 7u),
                                      subgroupBroadcast(y[2], 7u), subgroupBroadcast(y[3], 7u)));
        } else {
            q = mat4x4<f32>(subgroupBroadcast(y[3], 4u), subgroupBroadcast(y[3], 5u),
                            subgroupBroadcast(y[3], 6u), subgroupBroadcast(y[3], 7u));
        }
        c60l += bl * q[0]; c60h += bh * q[0];
        c61l += bl * q[1]; c61h += bh * q[1];
        c62l += bl * q[2]; c62h += bh * q[2];
        c63l += bl * q[3]; c63h += bh * q[3];
    }

    let cb = bi * p.m * p.n;
    let b8 = sg_bias(j0);
    // Eight rows stored per iteration, then the rest shifted up eight: a loop of eight keeps the
    // copies to 112 per iteration (one row per iteration would copy 126 x 64 times, as long as
    // the GEMM itself at K = 128) and the inlined stores to eight.
    let rows = min(64u, p.m - min(r0, p.m));
    for (var i = 0u; i < rows; i += 8u) {
        sg_store_row(cb, r0 + i + 0u, j0, c0l, c0h, b8);
        sg_store_row(cb, r0 + i + 1u, j0, c1l, c1h, b8);
        sg_store_row(cb, r0 + i + 2u, j0, c2l, c2h, b8);
        sg_store_row(cb, r0 + i + 3u, j0, c3l, c3h, b8);
        sg_store_row(cb, r0 + i + 4u, j0, c4l, c4h, b8);
        sg_store_row(cb, r0 + i + 5u, j0, c5l, c5h, b8);
        sg_store_row(cb, r0 + i + 6u, j0, c6l, c6h, b8);
        sg_store_row(cb, r0 + i + 7u, j0, c7l, c7h, b8);
        c0l = c8l; c0h = c8h; c1l = c9l; c1h = c9h; c2l = c10l; c2h = c10h; c3l = c11l; c3h = c11h;
        c4l = c12l; c4h = c12h; c5l = c13l; c5h = c13h; c6l = c14l; c6h = c14h;
        c7l = c15l; c7h = c15h; c8l = c16l; c8h = c16h; c9l = c17l; c9h = c17h;
        c10l = c18l; c10h = c18h; c11l = c19l; c11h = c19h; c12l = c20l; c12h = c20h;
        c13l = c21l; c13h = c21h; c14l = c22l; c14h = c22h; c15l = c23l; c15h = c23h;
        c16l = c24l; c16h = c24h; c17l = c25l; c17h = c25h; c18l = c26l; c18h = c26h;
        c19l = c27l; c19h = c27h; c20l = c28l; c20h = c28h; c21l = c29l; c21h = c29h;
        c22l = c30l; c22h = c30h; c23l = c31l; c23h = c31h; c24l = c32l; c24h = c32h;
        c25l = c33l; c25h = c33h; c26l = c34l; c26h = c34h; c27l = c35l; c27h = c35h;
        c28l = c36l; c28h = c36h; c29l = c37l; c29h = c37h; c30l = c38l; c30h = c38h;
        c31l = c39l; c31h = c39h; c32l = c40l; c32h = c40h; c33l = c41l; c33h = c41h;
        c34l = c42l; c34h = c42h; c35l = c43l; c35h = c43h; c36l = c44l; c36h = c44h;
        c37l = c45l; c37h = c45h; c38l = c46l; c38h = c46h; c39l = c47l; c39h = c47h;
        c40l = c48l; c40h = c48h; c41l = c49l; c41h = c49h; c42l = c50l; c42h = c50h;
        c43l = c51l; c43h = c51h; c44l = c52l; c44h = c52h; c45l = c53l; c45h = c53h;
        c46l = c54l; c46h = c54h; c47l = c55l; c47h = c55h; c48l = c56l; c48h = c56h;
        c49l = c57l; c49h = c57h; c50l = c58l; c50h = c58h; c51l = c59l; c51h = c59h;
        c52l = c60l; c52h = c60h; c53l = c61l; c53h = c61h; c54l = c62l; c54h = c62h;
        c55l = c63l; c55h = c63h;
    }
}
