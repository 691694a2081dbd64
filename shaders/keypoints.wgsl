// Keypoint family: spatial soft-argmax.
//
// One workgroup per map (row = b * K + k of x [B, K, H, W]): the max of the map, then the sums of
// exp(v - max) and of exp(v - max) times the pixel centre's x and y in [-1, 1]; the row's output
// is the pair (sum_x / sum, sum_y / sum). Subtracting the max keeps exp finite for any logit the
// storage type holds; the sums are f32 whatever the storage is.

struct Params {
    rows: u32,
    h: u32,
    w: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<elem>;
@group(0) @binding(2) var<storage, read_write> y: array<elem>;

// A power of two (the tree reductions halve it).
override WG: u32 = 64u;

const MAX_WG: u32 = 256u;
var<workgroup> red_s: array<f32, MAX_WG>;
var<workgroup> red_x: array<f32, MAX_WG>;
var<workgroup> red_y: array<f32, MAX_WG>;

@compute @workgroup_size(WG)
fn soft_argmax(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let row = wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
    if (row >= p.rows) {
        return;
    }
    let n = p.h * p.w;
    let base = row * n;

    var m = -3.0e38;
    for (var i = lid; i < n; i += WG) {
        m = max(m, f32(x[base + i]));
    }
    red_s[lid] = m;
    workgroupBarrier();
    for (var step = WG / 2u; step > 0u; step = step / 2u) {
        if (lid < step) {
            red_s[lid] = max(red_s[lid], red_s[lid + step]);
        }
        workgroupBarrier();
    }
    let top = red_s[0];
    workgroupBarrier();

    let inv_w = 1.0 / f32(p.w);
    let inv_h = 1.0 / f32(p.h);
    var s = 0.0;
    var sx = 0.0;
    var sy = 0.0;
    for (var i = lid; i < n; i += WG) {
        let e = exp(f32(x[base + i]) - top);
        s += e;
        sx += e * (f32(2u * (i % p.w) + 1u) * inv_w - 1.0);
        sy += e * (f32(2u * (i / p.w) + 1u) * inv_h - 1.0);
    }
    red_s[lid] = s;
    red_x[lid] = sx;
    red_y[lid] = sy;
    workgroupBarrier();
    for (var step = WG / 2u; step > 0u; step = step / 2u) {
        if (lid < step) {
            red_s[lid] += red_s[lid + step];
            red_x[lid] += red_x[lid + step];
            red_y[lid] += red_y[lid + step];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        y[2u * row] = elem(red_x[0] / red_s[0]);
        y[2u * row + 1u] = elem(red_y[0] / red_s[0]);
    }
}
