// Point tracking by coarse-to-fine patch matching over an image pyramid.
//
// The pyramid is one flat buffer: level l of every plane (T frames x C channels) is stored
// contiguously at level_off[l], planes of size level_w[l] x level_h[l]. Level 0 is the input;
// level l+1 averages the in-bounds pixels of each 2x2 block of level l (odd sizes round up).
// Positions are in level-0 pixel-index coordinates (pixel (x, y) has its centre at (x, y)).

struct PyrParams {
    planes: u32,
    src_off: u32,
    dst_off: u32,
    sw: u32,
    sh: u32,
    dw: u32,
    dh: u32,
    _pad: u32,
}

struct TrackParams {
    n: u32,
    frames: u32,
    channels: u32,
    levels: u32,
    // Search radius (pixels) at the coarsest level; finer levels refine by +-REFINE.
    radius: u32,
    _pad0: u32,
    // Forward-backward error (level-0 px) and mean per-pixel matching cost above which a point
    // is marked not visible in a frame.
    fb_thresh: f32,
    cost_thresh: f32,
    // Penalty per squared pixel of distance from the prediction: breaks ties inside flat regions
    // towards the smallest motion instead of an arbitrary candidate.
    prior: f32,
    _pad1: f32,
    _pad2: f32,
    _pad3: f32,
    // Per level, packed four per vec4 (uniform arrays need 16-byte elements); levels <= 8.
    level_off: array<vec4<u32>, 2>,
    level_w: array<vec4<u32>, 2>,
    level_h: array<vec4<u32>, 2>,
}

override WG: u32 = 64u;
override REFINE: i32 = 2;

// Patch half-size. A constant rather than an override because it sizes a private array.
const PR: i32 = 1;
const PD: i32 = 3; // 2 * PR + 1
const MAX_C: u32 = 3u;
// Squared colour differences are truncated here so partial occlusion (the arm entering a patch)
// cannot outweigh the rest of the patch.
const TRUNC: f32 = 0.09;
// Summed squared difference under which a patch counts as unchanged: below one 8-bit step on a
// single value, so only identical pixels pass.
const STILL_COST: f32 = 4e-6;

@group(0) @binding(0) var<uniform> pp: PyrParams;
@group(0) @binding(0) var<uniform> tp: TrackParams;

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

// ---------------------------------------------------------------------------------------------
// Pyramid: level 0 copy, then one dispatch per coarser level within the same buffer.

@group(0) @binding(1) var<storage, read> frames_in: array<elem>;
@group(0) @binding(2) var<storage, read_write> pyr_out: array<elem>;

@compute @workgroup_size(WG)
fn pyr_copy(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= pp.planes * pp.sw * pp.sh) { return; }
    pyr_out[pp.dst_off + i] = frames_in[i];
}

@group(0) @binding(1) var<storage, read_write> pyr_rw: array<elem>;

@compute @workgroup_size(WG)
fn pyr_down(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    let dsize = pp.dw * pp.dh;
    if (i >= pp.planes * dsize) { return; }
    let plane = i / dsize;
    let r = i % dsize;
    let x = (r % pp.dw) * 2u;
    let y = (r / pp.dw) * 2u;
    let base = pp.src_off + plane * pp.sw * pp.sh;
    var acc = 0.0;
    var cnt = 0.0;
    for (var dy = 0u; dy < 2u; dy++) {
        for (var dx = 0u; dx < 2u; dx++) {
            if (x + dx < pp.sw && y + dy < pp.sh) {
                acc += f32(pyr_rw[base + (y + dy) * pp.sw + x + dx]);
                cnt += 1.0;
            }
        }
    }
    pyr_rw[pp.dst_off + i] = elem(acc / max(cnt, 1.0));
}

// ---------------------------------------------------------------------------------------------
// Tracking: one invocation per point, frames in order.

@group(0) @binding(1) var<storage, read> pyr: array<elem>;
@group(0) @binding(2) var<storage, read> points: array<elem>;
@group(0) @binding(3) var<storage, read_write> tracks: array<elem>;
@group(0) @binding(4) var<storage, read_write> vis: array<elem>;

fn lvl_off(l: u32) -> u32 {
    return tp.level_off[l / 4u][l % 4u];
}
fn lvl_w(l: u32) -> u32 {
    return tp.level_w[l / 4u][l % 4u];
}
fn lvl_h(l: u32) -> u32 {
    return tp.level_h[l / 4u][l % 4u];
}

// Pixel of frame f, channel c at level l; coordinates are clamped (border replicate), which is
// also what keeps every read in bounds.
fn px(l: u32, f: u32, c: u32, x: i32, y: i32) -> f32 {
    let w = lvl_w(l);
    let h = lvl_h(l);
    let xc = u32(clamp(x, 0, i32(w) - 1));
    let yc = u32(clamp(y, 0, i32(h) - 1));
    let plane = f * tp.channels + c;
    return f32(pyr[lvl_off(l) + plane * w * h + yc * w + xc]);
}

fn bilinear(l: u32, f: u32, c: u32, p: vec2<f32>) -> f32 {
    let b = floor(p);
    let t = p - b;
    let x = i32(b.x);
    let y = i32(b.y);
    let top = mix(px(l, f, c, x, y), px(l, f, c, x + 1, y), t.x);
    let bot = mix(px(l, f, c, x, y + 1), px(l, f, c, x + 1, y + 1), t.x);
    return mix(top, bot, t.y);
}

fn to_level(p: vec2<f32>, l: u32) -> vec2<f32> {
    let s = f32(1u << l);
    return (p + 0.5) / s - 0.5;
}

fn from_level(p: vec2<f32>, l: u32) -> vec2<f32> {
    let s = f32(1u << l);
    return (p + 0.5) * s - 0.5;
}

var<private> tpl: array<f32, 27>; // PD * PD * MAX_C

fn load_template(l: u32, f: u32, centre: vec2<f32>) {
    for (var c = 0u; c < min(tp.channels, MAX_C); c++) {
        for (var dy = -PR; dy <= PR; dy++) {
            for (var dx = -PR; dx <= PR; dx++) {
                let k = (c * u32(PD) + u32(dy + PR)) * u32(PD) + u32(dx + PR);
                tpl[k] = bilinear(l, f, c, centre + vec2<f32>(f32(dx), f32(dy)));
            }
        }
    }
}

fn patch_cost(l: u32, f: u32, x: i32, y: i32) -> f32 {
    var s = 0.0;
    for (var c = 0u; c < min(tp.channels, MAX_C); c++) {
        for (var dy = -PR; dy <= PR; dy++) {
            for (var dx = -PR; dx <= PR; dx++) {
                let k = (c * u32(PD) + u32(dy + PR)) * u32(PD) + u32(dx + PR);
                let d = px(l, f, c, x + dx, y + dy) - tpl[k];
                s += min(d * d, TRUNC);
            }
        }
    }
    return s;
}

// Sub-pixel offset of a parabola's minimum through costs at -1, 0, +1 (0 when flat or not a
// minimum).
fn parabola(cm: f32, c0: f32, cp: f32) -> f32 {
    let den = cm - 2.0 * c0 + cp;
    if (den <= 1e-12) { return 0.0; }
    return clamp(0.5 * (cm - cp) / den, -0.5, 0.5);
}

struct Match {
    pos: vec2<f32>,
    cost: f32,
}

// Finds the patch of frame fa at pa in frame fb, starting from the prediction `init`.
fn match_point(fa: u32, pa: vec2<f32>, fb: u32, init: vec2<f32>) -> Match {
    // Most of a scene does not change between frames: a patch found unchanged at a whole-pixel
    // prediction is the search's answer anyway (zero cost, zero prior), so skip the search.
    let still = vec2<i32>(round(init));
    if (all(vec2<f32>(still) == init)) {
        load_template(0u, fa, pa);
        let s = patch_cost(0u, fb, still.x, still.y);
        if (s <= STILL_COST) { return Match(init, s); }
    }
    var est = init;
    var best_cost = 0.0;
    for (var li = i32(tp.levels) - 1; li >= 0; li--) {
        let l = u32(li);
        load_template(l, fa, to_level(pa, l));
        let pred = to_level(est, l);
        let c = vec2<i32>(round(pred));
        var r = REFINE;
        if (li == i32(tp.levels) - 1) { r = i32(tp.radius); }
        var best = c;
        best_cost = 1e30;
        for (var dy = -r; dy <= r; dy++) {
            for (var dx = -r; dx <= r; dx++) {
                let q = c + vec2<i32>(dx, dy);
                let off = vec2<f32>(q) - pred;
                let cost = patch_cost(l, fb, q.x, q.y) + tp.prior * dot(off, off);
                if (cost < best_cost) {
                    best_cost = cost;
                    best = q;
                }
            }
        }
        var sub = vec2<f32>(0.0);
        if (l == 0u) {
            let cx0 = patch_cost(0u, fb, best.x - 1, best.y);
            let cx1 = patch_cost(0u, fb, best.x + 1, best.y);
            let cy0 = patch_cost(0u, fb, best.x, best.y - 1);
            let cy1 = patch_cost(0u, fb, best.x, best.y + 1);
            let c00 = patch_cost(0u, fb, best.x, best.y);
            sub = vec2<f32>(parabola(cx0, c00, cx1), parabola(cy0, c00, cy1));
            best_cost = c00;
        }
        est = from_level(vec2<f32>(best) + sub, l);
    }
    return Match(est, best_cost);
}

@compute @workgroup_size(WG)
fn track(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= tp.n) { return; }
    let p0 = vec2<f32>(f32(points[2u * i]), f32(points[2u * i + 1u]));
    let npx = f32(PD * PD) * f32(min(tp.channels, MAX_C));
    let out = i * tp.frames;
    tracks[2u * out] = elem(p0.x);
    tracks[2u * out + 1u] = elem(p0.y);
    vis[out] = elem(1.0);
    // Padding (negative x): a fixed-size point list serves clips with fewer points to track.
    if (p0.x < 0.0) {
        for (var f = 1u; f < tp.frames; f++) {
            tracks[2u * (out + f)] = elem(p0.x);
            tracks[2u * (out + f) + 1u] = elem(p0.y);
            vis[out + f] = elem(0.0);
        }
        return;
    }
    var last = p0;
    for (var f = 1u; f < tp.frames; f++) {
        let fwd = match_point(0u, p0, f, last);
        let bwd = match_point(f, fwd.pos, 0u, fwd.pos);
        let fb = distance(bwd.pos, p0);
        let visible = fb <= tp.fb_thresh && fwd.cost / npx <= tp.cost_thresh;
        tracks[2u * (out + f)] = elem(fwd.pos.x);
        tracks[2u * (out + f) + 1u] = elem(fwd.pos.y);
        vis[out + f] = elem(select(0.0, 1.0, visible));
        if (visible) { last = fwd.pos; }
    }
}
