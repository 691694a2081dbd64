// Shared by conv.wgsl, conv_sg.wgsl and conv_sg32.wgsl: conv2d's uniform, bindings, override
// constants, weight and input loads and the fused epilogue.

struct Params {
    n: u32,       // images in this dispatch
    c1: u32,
    c2: u32,
    h: u32,
    w: u32,
    cout: u32,
    ho: u32,
    wo: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad_t: u32,
    pad_l: u32,
    ktot: u32,    // (c1 + c2) * kh * kw
    cout4: u32,   // packed weight row length in vec4s
    wo_tiles: u32,
    co_tiles: u32,
    tiles: u32,   // invocation tiles (register entry) or workgroup tiles (workgroup entry)
    m_tiles: u32,
    x_off: u32,   // element shifts of each binding's sub-range (batch splitting)
    x2_off: u32,
    res_off: u32,
    y_off: u32,
    alpha: f32,
    beta: f32,
    bias_frames: u32, // 0: bias [Cout]; f > 0: bias [N / f, Cout], a row per f images (per clip)
    img0: u32,        // this dispatch's first image in the whole batch (bias rows)
    epilogue: u32,    // RUNTIME_EPILOGUE: activation code | 256 (bias) | 512 (residual)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<elem>;
@group(0) @binding(2) var<storage, read> x2: array<elem>;
@group(0) @binding(3) var<storage, read> wt: array<elem4>;
@group(0) @binding(4) var<storage, read> bias: array<elem>;
@group(0) @binding(5) var<storage, read> res: array<elem>;
@group(0) @binding(6) var<storage, read_write> y: array<elem>;

override WG: u32 = 64u;
override TP: u32 = 8u;    // register entry: consecutive output pixels of one row, 4 or 8
override TC4: u32 = 2u;   // register entry: groups of 4 output channels, 1 or 2
override ACT: u32 = 0u;   // elementwise::UnaryKind code
override HAS_X2: u32 = 0u;
override HAS_BIAS: u32 = 0u;
override HAS_RES: u32 = 0u;
override PACKED: u32 = 0u;
override WIN3: u32 = 0u;  // register entry: 3x3 kernel at stride 1 (sliding-window loads)
// Subgroup entries only: tensors are [N, H, C, W] instead of [N, C, H, W]. A clip [B, F, C, h, w]
// is such a tensor with H = F frames and W = h*w pixels, so a (kt x 1) kernel over it is the
// AVDC temporal conv, run by the same implicit GEMM as the spatial one.
override FRAMES_OUTER: u32 = 0u;
// Read the epilogue (activation, bias, residual) from p.epilogue instead of ACT, HAS_BIAS and
// HAS_RES. The subgroup entries do: creating one of their large pipelines costs lavapipe about
// 0.5 s, and an epilogue branch on a uniform costs nothing next to the reduction.
override RUNTIME_EPILOGUE: u32 = 0u;

fn epi_act() -> u32 {
    if (RUNTIME_EPILOGUE != 0u) { return p.epilogue & 255u; }
    return ACT;
}

fn epi_bias() -> bool {
    if (RUNTIME_EPILOGUE != 0u) { return (p.epilogue & 256u) != 0u; }
    return HAS_BIAS != 0u;
}

fn epi_res() -> bool {
    if (RUNTIME_EPILOGUE != 0u) { return (p.epilogue & 512u) != 0u; }
    return HAS_RES != 0u;
}

// The formulas of elementwise's `unary`, so fused and unfused activations agree.
#include "activation.wgsl"

fn act(v: f32) -> f32 {
    return unary_act(epi_act(), v, p.alpha, p.beta);
}

fn linear_wg(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
}

// Weights of output channels 4*q .. 4*q+3 at reduction index k; zero past Cout.
fn load_w4(k: u32, q: u32) -> vec4<f32> {
    if (PACKED != 0u) {
        if (q >= p.cout4) { return vec4<f32>(0.0); }
        return vec4<f32>(wt[k * p.cout4 + q]);
    }
    var r = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) {
        let co = q * 4u + j;
        if (co < p.cout) {
            let i = co * p.ktot + k;
            r[j] = f32(wt[i / 4u][i % 4u]);
        }
    }
    return r;
}

fn load_w1(k: u32, co: u32) -> f32 {
    if (co >= p.cout) { return 0.0; }
    var i = co * p.ktot + k;
    if (PACKED != 0u) { i = k * p.cout4 * 4u + co; }
    return f32(wt[i / 4u][i % 4u]);
}

// Input value of source `src` (0: x, 1: x2) at flat index i of its sub-range.
fn load_x(src: u32, i: u32) -> f32 {
    if (src == 0u) { return f32(x[p.x_off + i]); }
    return f32(x2[p.x2_off + i]);
}

fn bias_at(img: u32, co: u32) -> f32 {
    if (p.bias_frames == 0u) { return f32(bias[co]); }
    return f32(bias[((p.img0 + img) / p.bias_frames) * p.cout + co]);
}

// Element index of output (img, co, pix) within this dispatch's sub-range.
fn out_index(img: u32, co: u32, pix: u32) -> u32 {
    if (FRAMES_OUTER != 0u) {
        return ((img * p.ho + pix / p.wo) * p.cout + co) * p.wo + pix % p.wo;
    }
    return (img * p.cout + co) * p.ho * p.wo + pix;
}

// out = act(acc + bias) + residual: the ResBlock order (conv, then activation, then skip add).
fn store(img: u32, co: u32, pix: u32, acc: f32) {
    var v = acc;
    if (epi_bias()) { v += bias_at(img, co); }
    v = act(v);
    let i = out_index(img, co, pix);
    if (epi_res()) { v += f32(res[p.res_off + i]); }
    y[p.y_off + i] = elem(v);
}

// Input value at column ix of an input row, zero outside the image. The load index is clamped
// so it is always in bounds and the zeroing is a select, not a branch.
fn xat(src: u32, row: u32, ix: i32) -> f32 {
    let v = load_x(src, row + u32(clamp(ix, 0, i32(p.w) - 1)));
    return select(0.0, v, ix >= 0 && ix < i32(p.w));
}

fn store4(img: u32, co0: u32, pix: u32, a: vec4<f32>) {
    if (co0 < p.cout) { store(img, co0, pix, a.x); }
    if (co0 + 1u < p.cout) { store(img, co0 + 1u, pix, a.y); }
    if (co0 + 2u < p.cout) { store(img, co0 + 2u, pix, a.z); }
    if (co0 + 3u < p.cout) { store(img, co0 + 3u, pix, a.w); }
}

// One output pixel's 4*TC4 channels, if the pixel exists.
fn store_px(img: u32, oy: u32, ox: u32, co0: u32, a: vec4<f32>, b: vec4<f32>) {
    if (ox >= p.wo) { return; }
    let pix = oy * p.wo + ox;
    store4(img, co0, pix, a);
    if (TC4 > 1u) { store4(img, co0 + 4u, pix, b); }
}
