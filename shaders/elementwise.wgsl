// Elementwise unary and broadcast binary ops. Storage is `elem` (f32 or f16), math is f32.
// The op is an override constant; shapes and broadcast strides come in the uniform block.

struct Params {
    n: u32,
    rank: u32,
    alpha: f32,
    beta: f32,
    // Dims and strides packed four per vec4 (uniform arrays need 16-byte elements); rank <= 8.
    out_shape: array<vec4<u32>, 2>,
    a_strides: array<vec4<u32>, 2>,
    b_strides: array<vec4<u32>, 2>,
}

@group(0) @binding(0) var<uniform> p: Params;

// The UN_* codes and formulas of `unary`.
#include "activation.wgsl"

override OP: u32 = 0u;
override WG: u32 = 256u;

const BIN_ADD: u32 = 0u;
const BIN_SUB: u32 = 1u;
const BIN_MUL: u32 = 2u;
const BIN_DIV: u32 = 3u;

fn dim_at(a: array<vec4<u32>, 2>, i: u32) -> u32 {
    return a[i / 4u][i % 4u];
}

fn apply_unary(x: f32) -> f32 {
    return unary_act(OP, x, p.alpha, p.beta);
}

fn apply_binary(a: f32, b: f32) -> f32 {
    switch OP {
        case 1u: { return a - b; }
        case 2u: { return a * b; }
        case 3u: { return a / b; }
        default: { return a + b; }
    }
}

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

@group(0) @binding(1) var<storage, read> x: array<elem>;
@group(0) @binding(2) var<storage, read_write> y: array<elem>;

@compute @workgroup_size(WG)
fn unary(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= p.n) { return; }
    y[i] = elem(apply_unary(f32(x[i])));
}

// Binary ops with numpy broadcasting: a and b strides are 0 on broadcast dims.
// (These bindings reuse numbers 1-2 with another access mode; that is allowed because no entry
// point uses both sets.)
@group(0) @binding(1) var<storage, read> lhs: array<elem>;
@group(0) @binding(2) var<storage, read> rhs: array<elem>;
@group(0) @binding(3) var<storage, read_write> out: array<elem>;

@compute @workgroup_size(WG)
fn binary(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= p.n) { return; }
    // Rank 1 after the host's dim collapsing (same shapes): no index division at all.
    if (p.rank == 1u) {
        out[i] = elem(apply_binary(f32(lhs[i * p.a_strides[0].x]), f32(rhs[i * p.b_strides[0].x])));
        return;
    }
    var rem = i;
    var ia = 0u;
    var ib = 0u;
    for (var d = i32(p.rank) - 1; d >= 0; d--) {
        let size = dim_at(p.out_shape, u32(d));
        let c = rem % size;
        rem = rem / size;
        ia += c * dim_at(p.a_strides, u32(d));
        ib += c * dim_at(p.b_strides, u32(d));
    }
    out[i] = elem(apply_binary(f32(lhs[ia]), f32(rhs[ib])));
}
