// Temporal conv1d along frames (AVDC's pseudo-3D conv, temporal half) as one GEMM per output
// frame, for adapters whose subgroups are exactly 8 lanes (a separate module: subgroup builtins do
// not compile without the feature). Clips are [B, F, C, HW], so the kt input frames around output
// frame f are kt * C contiguous rows of HW: y[b, f] [Cout, HW] = W [Cout, kt * C] x those rows, with
// the frames past either end of the clip left out of K (zero padding).
//
// conv_sg8 with FRAMES_OUTER runs this conv as a direct conv: per tap each lane gathers four
// scalars with padding selects and index math. Here every load is an aligned vec4 and the taps
// are K steps, as in matmul_sg.wgsl's mm_sg8 with a transposed a (same lane layout): one subgroup
// computes 32 output channels x 64 pixels; lane l loads channels r0 + 4 l.. of the packed weight
// [Cin, kt, round4(Cout)] at 4 input channels and broadcasts them, and owns pixels j0 = 8 l..
// (two quads of each input row it loads itself). The epilogue adds the bias ([Cout], or [B, Cout]
// per clip) and the residual. The op takes this entry where Cin and HW are multiples of 4 and
// the weight is packed; channels and pixels past the end are clamped on load, not stored.

#include "temporal_params.wgsl"

@group(0) @binding(0) var<uniform> tp: TParams;
@group(0) @binding(1) var<storage, read> tx: array<elem4>;
@group(0) @binding(2) var<storage, read> tw: array<elem4>;
// Without a bias or residual the op binds x here again; HAS_BIAS / HAS_RES = 0 never read them.
@group(0) @binding(3) var<storage, read> tbias: array<elem>;
@group(0) @binding(4) var<storage, read> tres: array<elem>;
@group(0) @binding(5) var<storage, read_write> ty: array<elem>;

override HAS_BIAS: u32 = 0u;
override HAS_RES: u32 = 0u;

fn linear_wg(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
}

// Column t: output channels co..co+3 (this lane's, clamped) at input channel ci + t of tap dt.
fn weight_quads(co: u32, ci: u32, dt: u32) -> mat4x4<f32> {
    let row = tp.cout4 * 4u;
    let q = (ci * tp.kt + dt) * row + co;
    let s = tp.kt * row;
    return mat4x4<f32>(vec4<f32>(tw[q >> 2u]), vec4<f32>(tw[(q + s) >> 2u]),
                       vec4<f32>(tw[(q + 2u * s) >> 2u]), vec4<f32>(tw[(q + 3u * s) >> 2u]));
}

// Column t: pixels j..j+3 (clamped) of input row `row` + t, rows counted over the whole chunk.
fn input_quads(row: u32, j: u32) -> mat4x4<f32> {
    let q = tp.x_off + row * tp.hw + min(j, tp.hw - 4u);
    return mat4x4<f32>(vec4<f32>(tx[q >> 2u]), vec4<f32>(tx[(q + tp.hw) >> 2u]),
                       vec4<f32>(tx[(q + 2u * tp.hw) >> 2u]), vec4<f32>(tx[(q + 3u * tp.hw) >> 2u]));
}

// Output channel co of chunk frame `frame` (clip `clip` of the chunk), pixels j..j+7.
fn store_row(frame: u32, clip: u32, co: u32, j: u32, lo: vec4<f32>, hi: vec4<f32>) {
    if (co >= tp.cout) { return; }
    var bias = 0.0;
    if (HAS_BIAS != 0u) {
        bias = f32(tbias[select(co, (tp.clip0 + clip) * tp.cout + co, tp.bias_per_clip != 0u)]);
    }
    let o = (frame * tp.cout + co) * tp.hw;
    let v = array<vec4<f32>, 2>(lo, hi);
    for (var s = 0u; s < 8u; s++) {
        let jj = j + s;
        if (jj < tp.hw) {
            var r = v[s / 4u][s % 4u] + bias;
            if (HAS_RES != 0u) { r += f32(tres[tp.res_off + o + jj]); }
            ty[tp.y_off + o + jj] = elem(r);
        }
    }
}

@compute @workgroup_size(8)
fn temporal_mm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(subgroup_invocation_id) lane: u32) {
    // One subgroup per workgroup, so the broadcasts below stay in uniform control flow.
    let w = linear_wg(wg, nwg);
    let per_frame = tp.co_tiles * tp.hw_tiles;
    if (w >= per_frame * tp.b * tp.f) { return; }
    let frame = w / per_frame;
    let clip = frame / tp.f;
    let f = frame % tp.f;
    let r0 = (w % per_frame / tp.hw_tiles) * 32u;
    let j0 = (w % per_frame % tp.hw_tiles) * 64u + 8u * lane;
    let co = min(r0 + 4u * lane, tp.cout4 * 4u - 4u);
    // Taps whose input frame f - pad + dt lies in the clip.
    let dt_lo = select(0u, tp.pad - f, f < tp.pad);
    let dt_hi = min(tp.kt, tp.f + tp.pad - f);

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
    for (var dt = dt_lo; dt < dt_hi; dt++) {
        let row0 = (frame + dt - tp.pad) * tp.cin;
        for (var ci = 0u; ci < tp.cin; ci += 4u) {
            let wq = weight_quads(co, ci, dt);
            let bl = input_quads(row0 + ci, j0);
            let bh = input_quads(row0 + ci, j0 + 4u);
            // channels 0..3 (lane 0's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 0u), subgroupBroadcast(wq[1], 0u),
                                      subgroupBroadcast(wq[2], 0u), subgroupBroadcast(wq[3], 0u)));
            c0l += bl * q[0]; c0h += bh * q[0];
            c1l += bl * q[1]; c1h += bh * q[1];
            c2l += bl * q[2]; c2h += bh * q[2];
            c3l += bl * q[3]; c3h += bh * q[3];
            // channels 4..7 (lane 1's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 1u), subgroupBroadcast(wq[1], 1u),
                                      subgroupBroadcast(wq[2], 1u), subgroupBroadcast(wq[3], 1u)));
            c4l += bl * q[0]; c4h += bh * q[0];
            c5l += bl * q[1]; c5h += bh * q[1];
            c6l += bl * q[2]; c6h += bh * q[2];
            c7l += bl * q[3]; c7h += bh * q[3];
            // channels 8..11 (lane 2's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 2u), subgroupBroadcast(wq[1], 2u),
                                      subgroupBroadcast(wq[2], 2u), subgroupBroadcast(wq[3], 2u)));
            c8l += bl * q[0]; c8h += bh * q[0];
            c9l += bl * q[1]; c9h += bh * q[1];
            c10l += bl * q[2]; c10h += bh * q[2];
            c11l += bl * q[3]; c11h += bh * q[3];
            // channels 12..15 (lane 3's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 3u), subgroupBroadcast(wq[1], 3u),
                                      subgroupBroadcast(wq[2], 3u), subgroupBroadcast(wq[3], 3u)));
            c12l += bl * q[0]; c12h += bh * q[0];
            c13l += bl * q[1]; c13h += bh * q[1];
            c14l += bl * q[2]; c14h += bh * q[2];
            c15l += bl * q[3]; c15h += bh * q[3];
            // channels 16..19 (lane 4's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 4u), subgroupBroadcast(wq[1], 4u),
                                      subgroupBroadcast(wq[2], 4u), subgroupBroadcast(wq[3], 4u)));
            c16l += bl * q[0]; c16h += bh * q[0];
            c17l += bl * q[1]; c17h += bh * q[1];
            c18l += bl * q[2]; c18h += bh * q[2];
            c19l += bl * q[3]; c19h += bh * q[3];
            // channels 20..23 (lane 5's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 5u), subgroupBroadcast(wq[1], 5u),
                                      subgroupBroadcast(wq[2], 5u), subgroupBroadcast(wq[3], 5u)));
            c20l += bl * q[0]; c20h += bh * q[0];
            c21l += bl * q[1]; c21h += bh * q[1];
            c22l += bl * q[2]; c22h += bh * q[2];
            c23l += bl * q[3]; c23h += bh * q[3];
            // channels 24..27 (lane 6's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 6u), subgroupBroadcast(wq[1], 6u),
                                      subgroupBroadcast(wq[2], 6u), subgroupBroadcast(wq[3], 6u)));
            c24l += bl * q[0]; c24h += bh * q[0];
            c25l += bl * q[1]; c25h += bh * q[1];
            c26l += bl * q[2]; c26h += bh * q[2];
            c27l += bl * q[3]; c27h += bh * q[3];
            // channels 28..31 (lane 7's quad)
            q = transpose(mat4x4<f32>(subgroupBroadcast(wq[0], 7u), subgroupBroadcast(wq[1], 7u),
                                      subgroupBroadcast(wq[2], 7u), subgroupBroadcast(wq[3], 7u)));
            c28l += bl * q[0]; c28h += bh * q[0];
            c29l += bl * q[1]; c29h += bh * q[1];
            c30l += bl * q[2]; c30h += bh * q[2];
            c31l += bl * q[3]; c31h += bh * q[3];
        }
    }

    // One store loop instead of 32 inlined epilogues (see mm_sg8): each iteration stores the
    // first row and shifts the others down one.
    let rows = min(32u, tp.cout - min(r0, tp.cout));
    for (var i = 0u; i < rows; i++) {
        store_row(frame, clip, r0 + i, j0, c0l, c0h);
        c0l = c1l; c0h = c1h; c1l = c2l; c1h = c2h; c2l = c3l; c2h = c3h; c3l = c4l; c3h = c4h;
        c4l = c5l; c4h = c5h; c5l = c6l; c5h = c6h; c6l = c7l; c6h = c7h; c7l = c8l; c7h = c8h;
        c8l = c9l; c8h = c9h; c9l = c10l; c9h = c10h; c10l = c11l; c10h = c11h;
        c11l = c12l; c11h = c12h; c12l = c13l; c12h = c13h; c13l = c14l; c13h = c14h;
        c14l = c15l; c14h = c15h; c15l = c16l; c15h = c16h; c16l = c17l; c16h = c17h;
        c17l = c18l; c17h = c18h; c18l = c19l; c18h = c19h; c19l = c20l; c19h = c20h;
        c20l = c21l; c20h = c21h; c21l = c22l; c21h = c22h; c22l = c23l; c22h = c23h;
        c23l = c24l; c23h = c24h; c24l = c25l; c24h = c25h; c25l = c26l; c25h = c26h;
        c26l = c27l; c26h = c27h; c27l = c28l; c27h = c28h; c28l = c29l; c28h = c29h;
        c29l = c30l; c29h = c30h; c30l = c31l; c30h = c31h;
    }
}
