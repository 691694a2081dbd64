// Shared by matmul.wgsl and matmul_sg.wgsl: the bindings, the uniform, the override constants
// both read, the epilogue activation and the batch and vec4 indexing helpers.

#include "activation.wgsl"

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
// Workgroup size (mm_reg, mm_v8, mm_sg8).
override WG: u32 = 64u;

fn activate(x: f32) -> f32 {
    return unary_act(ACT, x, p.act_alpha, p.act_beta);
}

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

fn linear_wg(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
}

// Aligned quad at element offset o (a multiple of 4).
fn a_vec4(o: u32) -> vec4<f32> {
    return vec4<f32>(a4[o >> 2u]);
}

fn b_vec4(o: u32) -> vec4<f32> {
    return vec4<f32>(b4[o >> 2u]);
}
