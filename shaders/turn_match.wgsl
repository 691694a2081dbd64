// Turn family: how far an object turned between two frames, by rotational template matching.
//
// One workgroup per clip. Each frame's soft mask is the colour similarity, exp(-|rgb - c|^2 /
// (2 sigma^2)), to the colour c under the clip's point in that frame (pick in `first`, place in
// `last`), on the pixels whose centres lie within `radius` of the point. The first mask's cells
// above `keep` are the template; the score of turn theta_j = -pi + 2 pi j / angles is the sum of
// template weight times the second mask, bilinearly sampled, at each template pixel rotated by
// theta_j about the first mask's centroid and moved onto the second's. The sums run over the
// window in row-major order, so the CPU reference can add in the same order.

struct Params {
    clips: u32,
    h: u32,
    w: u32,
    angles: u32,
    side: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    radius: f32,
    inv_two_sigma2: f32,
    keep: f32,
    _pad3: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> first: array<elem>;
@group(0) @binding(2) var<storage, read> last: array<elem>;
@group(0) @binding(3) var<storage, read> points: array<elem>;
@group(0) @binding(4) var<storage, read_write> scores: array<f32>;

override WG: u32 = 64u;

// The op rejects windows wider than this (radius < MAX_SIDE / 2 - 1).
const MAX_SIDE: u32 = 40u;
const MAX_CELLS: u32 = 1600u;
const PI: f32 = 3.14159265;
const TWO_PI: f32 = 6.28318531;

var<workgroup> mask_a: array<f32, MAX_CELLS>;
var<workgroup> mask_b: array<f32, MAX_CELLS>;
// Centroid of each mask (x, y), whether both masks have weight, and the second window's origin.
var<workgroup> frame: array<f32, 8>;

fn first_at(base: u32, c: u32, x: u32, y: u32) -> f32 {
    return f32(first[base + (c * p.h + y) * p.w + x]);
}

fn last_at(base: u32, c: u32, x: u32, y: u32) -> f32 {
    return f32(last[base + (c * p.h + y) * p.w + x]);
}

// Pixel-centre bilinear lookup, clamped to the image, of channel c at (u, v) in pixels.
fn colour(is_first: bool, base: u32, c: u32, u: f32, v: f32) -> f32 {
    let x = clamp(u - 0.5, 0.0, f32(p.w - 1u));
    let y = clamp(v - 0.5, 0.0, f32(p.h - 1u));
    let x0 = u32(floor(x));
    let y0 = u32(floor(y));
    let x1 = min(x0 + 1u, p.w - 1u);
    let y1 = min(y0 + 1u, p.h - 1u);
    let fx = x - f32(x0);
    let fy = y - f32(y0);
    var q: vec4<f32>;
    if (is_first) {
        q = vec4<f32>(first_at(base, c, x0, y0), first_at(base, c, x1, y0), first_at(base, c, x0, y1),
                      first_at(base, c, x1, y1));
    } else {
        q = vec4<f32>(last_at(base, c, x0, y0), last_at(base, c, x1, y0), last_at(base, c, x0, y1),
                      last_at(base, c, x1, y1));
    }
    return (q.x * (1.0 - fx) + q.y * fx) * (1.0 - fy) + (q.z * (1.0 - fx) + q.w * fx) * fy;
}

// Weight of window cell (ci, cj) of the window with origin (ox, oy) around (u, v).
fn weight(is_first: bool, base: u32, ox: i32, oy: i32, ci: u32, cj: u32, u: f32, v: f32,
          col: vec3<f32>) -> f32 {
    let i = ox + i32(ci);
    let j = oy + i32(cj);
    if (i < 0 || j < 0 || i >= i32(p.w) || j >= i32(p.h)) {
        return 0.0;
    }
    let du = f32(i) + 0.5 - u;
    let dv = f32(j) + 0.5 - v;
    if (du * du + dv * dv >= p.radius * p.radius) {
        return 0.0;
    }
    var d2 = 0.0;
    for (var c = 0u; c < 3u; c++) {
        var v_c: f32;
        if (is_first) {
            v_c = first_at(base, c, u32(i), u32(j));
        } else {
            v_c = last_at(base, c, u32(i), u32(j));
        }
        let e = v_c - col[c];
        d2 += e * e;
    }
    return exp(-d2 * p.inv_two_sigma2);
}

fn mask_b_at(ci: i32, cj: i32) -> f32 {
    let side = i32(p.side);
    if (ci < 0 || cj < 0 || ci >= side || cj >= side) {
        return 0.0;
    }
    return mask_b[u32(cj * side + ci)];
}

@compute @workgroup_size(WG)
fn turn_scores(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let clip = wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
    if (clip >= p.clips) {
        return;
    }
    let base = clip * 3u * p.h * p.w;
    let pu = f32(points[4u * clip]);
    let pv = f32(points[4u * clip + 1u]);
    let qu = f32(points[4u * clip + 2u]);
    let qv = f32(points[4u * clip + 3u]);
    let col_a = vec3<f32>(colour(true, base, 0u, pu, pv), colour(true, base, 1u, pu, pv),
                          colour(true, base, 2u, pu, pv));
    let col_b = vec3<f32>(colour(false, base, 0u, qu, qv), colour(false, base, 1u, qu, qv),
                          colour(false, base, 2u, qu, qv));
    let oxa = i32(floor(pu - p.radius));
    let oya = i32(floor(pv - p.radius));
    let oxb = i32(floor(qu - p.radius));
    let oyb = i32(floor(qv - p.radius));
    let cells = p.side * p.side;
    for (var k = lid; k < cells; k += WG) {
        let ci = k % p.side;
        let cj = k / p.side;
        mask_a[k] = weight(true, base, oxa, oya, ci, cj, pu, pv, col_a);
        mask_b[k] = weight(false, base, oxb, oyb, ci, cj, qu, qv, col_b);
    }
    workgroupBarrier();
    if (lid == 0u) {
        var sa = 0.0;
        var sax = 0.0;
        var say = 0.0;
        var sb = 0.0;
        var sbx = 0.0;
        var sby = 0.0;
        for (var k = 0u; k < cells; k++) {
            let x = f32(k % p.side) + 0.5;
            let y = f32(k / p.side) + 0.5;
            sa += mask_a[k];
            sax += mask_a[k] * x;
            say += mask_a[k] * y;
            sb += mask_b[k];
            sbx += mask_b[k] * x;
            sby += mask_b[k] * y;
        }
        // Centroids in window-local coordinates of each window.
        frame[0] = sax / max(sa, 1e-30);
        frame[1] = say / max(sa, 1e-30);
        frame[2] = sbx / max(sb, 1e-30);
        frame[3] = sby / max(sb, 1e-30);
        frame[4] = select(0.0, 1.0, sa > 0.0 && sb > 0.0);
    }
    workgroupBarrier();
    let valid = frame[4] > 0.5;
    let ca = vec2<f32>(frame[0], frame[1]);
    let cb = vec2<f32>(frame[2], frame[3]);
    for (var j = lid; j < p.angles; j += WG) {
        let theta = -PI + TWO_PI * f32(j) / f32(p.angles);
        let c = cos(theta);
        let s = sin(theta);
        var acc = 0.0;
        if (valid) {
            for (var k = 0u; k < cells; k++) {
                let a = mask_a[k];
                if (a <= p.keep) {
                    continue;
                }
                let dx = f32(k % p.side) + 0.5 - ca.x;
                let dy = f32(k / p.side) + 0.5 - ca.y;
                // Window-local position in the second window, then pixel-centre grid coordinates.
                let x = c * dx - s * dy + cb.x - 0.5;
                let y = s * dx + c * dy + cb.y - 0.5;
                let x0 = floor(x);
                let y0 = floor(y);
                let fx = x - x0;
                let fy = y - y0;
                let i = i32(x0);
                let jj = i32(y0);
                let b = (mask_b_at(i, jj) * (1.0 - fx) + mask_b_at(i + 1, jj) * fx) * (1.0 - fy)
                    + (mask_b_at(i, jj + 1) * (1.0 - fx) + mask_b_at(i + 1, jj + 1) * fx) * fy;
                acc += a * b;
            }
        }
        scores[clip * p.angles + j] = acc;
    }
}
