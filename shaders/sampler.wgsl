// Diffusion sampler updates, elementwise and fused: optional classifier-free guidance mix, x0
// prediction (eps or v objective, optional clamp), then one affine update
//   out = c_x0 x0 + c_eps eps + c_xt x_t + c_z z
// that covers DDIM (c_xt = 0) and the DDPM posterior (c_eps = 0). The coefficients are computed
// on the CPU per step (src/ops/sampler.rs) and travel in the uniform block.
// `*4` entry points handle whole vec4 groups; the scalar ones handle the last n % 4 elements
// from `base`.

struct Params {
    n: u32,
    base: u32,
    guidance: f32,
    clip: f32,
    // sqrt(alpha_bar_t), sqrt(1 - alpha_bar_t).
    a: f32,
    s: f32,
    c_x0: f32,
    c_eps: f32,
    c_xt: f32,
    c_z: f32,
    _pad: vec2<u32>,
}

@group(0) @binding(0) var<uniform> p: Params;

override WG: u32 = 256u;
// 0: the model predicts eps; 1: it predicts v.
override OBJECTIVE: u32 = 0u;
override CLIP: bool = false;
override HAS_UNCOND: bool = false;
override HAS_NOISE: bool = false;

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

fn guide(cond: vec4<f32>, uncond: vec4<f32>) -> vec4<f32> {
    return uncond + p.guidance * (cond - uncond);
}

struct Pred {
    x0: vec4<f32>,
    eps: vec4<f32>,
}

fn predict(xt: vec4<f32>, m: vec4<f32>) -> Pred {
    var r: Pred;
    if (OBJECTIVE == 1u) {
        r.x0 = p.a * xt - p.s * m;
        r.eps = p.s * xt + p.a * m;
    } else {
        r.x0 = (xt - p.s * m) / p.a;
        r.eps = m;
    }
    if (CLIP) {
        r.x0 = clamp(r.x0, vec4<f32>(-p.clip), vec4<f32>(p.clip));
        // The eps consistent with the clamped x0, so the update stays on the same trajectory.
        r.eps = (xt - p.a * r.x0) / p.s;
    }
    return r;
}

fn update(r: Pred, xt: vec4<f32>, z: vec4<f32>) -> vec4<f32> {
    return p.c_x0 * r.x0 + p.c_eps * r.eps + p.c_xt * xt + p.c_z * z;
}

// Step inputs: x_t, model output, uncond model output (read only with HAS_UNCOND), noise (read
// only with HAS_NOISE). Absent inputs are bound to x_t by the planner.
@group(0) @binding(1) var<storage, read> xt4: array<elem4>;
@group(0) @binding(2) var<storage, read> m4: array<elem4>;
@group(0) @binding(3) var<storage, read> u4: array<elem4>;
@group(0) @binding(4) var<storage, read> z4: array<elem4>;
@group(0) @binding(5) var<storage, read_write> out4: array<elem4>;
@group(0) @binding(6) var<storage, read_write> x0out4: array<elem4>;

fn step_vec4(i: u32) -> Pred {
    let xt = vec4<f32>(xt4[i]);
    var m = vec4<f32>(m4[i]);
    if (HAS_UNCOND) {
        m = guide(m, vec4<f32>(u4[i]));
    }
    return predict(xt, m);
}

fn noise4(i: u32) -> vec4<f32> {
    if (HAS_NOISE) {
        return vec4<f32>(z4[i]);
    }
    return vec4<f32>(0.0);
}

@compute @workgroup_size(WG)
fn step4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= p.n / 4u) { return; }
    let r = step_vec4(i);
    out4[i] = elem4(update(r, vec4<f32>(xt4[i]), noise4(i)));
}

@compute @workgroup_size(WG)
fn step_x0_4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= p.n / 4u) { return; }
    let r = step_vec4(i);
    out4[i] = elem4(update(r, vec4<f32>(xt4[i]), noise4(i)));
    x0out4[i] = elem4(r.x0);
}

// Scalar tail: the same math on lane 0 of a vec4.
@group(0) @binding(1) var<storage, read> xt1: array<elem>;
@group(0) @binding(2) var<storage, read> m1: array<elem>;
@group(0) @binding(3) var<storage, read> u1: array<elem>;
@group(0) @binding(4) var<storage, read> z1: array<elem>;
@group(0) @binding(5) var<storage, read_write> out1: array<elem>;
@group(0) @binding(6) var<storage, read_write> x0out1: array<elem>;

fn step_scalar(i: u32) -> Pred {
    let xt = vec4<f32>(f32(xt1[i]));
    var m = vec4<f32>(f32(m1[i]));
    if (HAS_UNCOND) {
        m = guide(m, vec4<f32>(f32(u1[i])));
    }
    return predict(xt, m);
}

fn noise1(i: u32) -> vec4<f32> {
    if (HAS_NOISE) {
        return vec4<f32>(f32(z1[i]));
    }
    return vec4<f32>(0.0);
}

@compute @workgroup_size(WG)
fn step(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let k = linear_index(wg, nwg, lid);
    if (k >= p.n) { return; }
    let i = p.base + k;
    let r = step_scalar(i);
    out1[i] = elem(update(r, vec4<f32>(f32(xt1[i])), noise1(i)).x);
}

@compute @workgroup_size(WG)
fn step_x0(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let k = linear_index(wg, nwg, lid);
    if (k >= p.n) { return; }
    let i = p.base + k;
    let r = step_scalar(i);
    out1[i] = elem(update(r, vec4<f32>(f32(xt1[i])), noise1(i)).x);
    x0out1[i] = elem(r.x0.x);
}

// Classifier-free guidance alone: uncond + w (cond - uncond).
@group(0) @binding(1) var<storage, read> cond4: array<elem4>;
@group(0) @binding(2) var<storage, read> uncond4: array<elem4>;
@group(0) @binding(3) var<storage, read_write> mix4: array<elem4>;

@compute @workgroup_size(WG)
fn cfg4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= p.n / 4u) { return; }
    mix4[i] = elem4(guide(vec4<f32>(cond4[i]), vec4<f32>(uncond4[i])));
}

@group(0) @binding(1) var<storage, read> cond1: array<elem>;
@group(0) @binding(2) var<storage, read> uncond1: array<elem>;
@group(0) @binding(3) var<storage, read_write> mix1: array<elem>;

@compute @workgroup_size(WG)
fn cfg(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let k = linear_index(wg, nwg, lid);
    if (k >= p.n) { return; }
    let i = p.base + k;
    mix1[i] = elem(guide(vec4<f32>(f32(cond1[i])), vec4<f32>(f32(uncond1[i]))).x);
}
