// Shared by conv_sg.wgsl and conv_sg32.wgsl (subgroup conv blocks): pixel geometry, branch-free
// input and weight loads, stores. Every module is its own file so that creating a pipeline only
// translates one large unrolled entry point.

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
