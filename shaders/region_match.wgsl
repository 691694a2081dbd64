// Region-level matching: for every x0 region k, frame f and displacement d on a lattice of step
// `step`, count the region's sampled pixels p (every `step`-th pixel of its bounding box that
// carries its label) whose x0 colour shows in frame f at p + d (within `thresh` on every
// channel); for d != 0 the frame must also differ from x0 at p + d. Out-of-frame targets count
// as no match. Comparing pixel to pixel rather than to a region's mean colour keeps shaded and
// textured regions matchable. The op reduces those counts to the best displacement per region
// and frame on the GPU, so only [T, K, 3] numbers come back rather than the whole volume.
//

struct Params {
    frames: u32,
    regions: u32,
    h: u32,
    w: u32,
    // Displacements run over -radius..=radius steps on each axis, `side` = 2 * radius + 1.
    radius: u32,
    side: u32,
    step: u32,
    _pad0: u32,
    thresh: f32,
    // Fraction of a region's sampled pixels that must match at zero displacement for the region
    // to count as still in place.
    still_fraction: f32,
    _pad1: f32,
    _pad2: f32,
}

@group(0) @binding(0) var<uniform> p: Params;

override WG: u32 = 64u;

// Frames [T, 3, H, W]; labels [H, W] with 0 = no region and k + 1 = region k; region table
// [K, 8] as (x0, y0, x1, y1 of the half-open bounding box, then 4 columns the kernel ignores).
@group(0) @binding(1) var<storage, read> frames: array<elem>;
@group(0) @binding(2) var<storage, read> labels: array<elem>;
@group(0) @binding(3) var<storage, read> table: array<elem>;
@group(0) @binding(4) var<storage, read_write> best: array<f32>;
// Scratch [T, K, 2]: in-place count, and 1 when the region is still in place.
@group(0) @binding(5) var<storage, read_write> in_place: array<u32>;
// Scratch [T, K, side, 2]: best count and displacement index per displacement row.
@group(0) @binding(6) var<storage, read_write> rows: array<u32>;

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

// Channels of frame f at pixel i as one colour.
fn colour(f: u32, i: u32) -> vec3<f32> {
    let hw = p.h * p.w;
    let base = f * 3u * hw + i;
    return vec3<f32>(f32(frames[base]), f32(frames[base + hw]), f32(frames[base + 2u * hw]));
}

fn close(a: vec3<f32>, b: vec3<f32>) -> bool {
    let d = abs(a - b);
    return max(d.x, max(d.y, d.z)) <= p.thresh;
}

// Whether x0's pixel i shows at (x, y) in frame f. Away from its place (`moved`) it must also
// land where frame f differs from x0: an object that moved covers something new, while a
// look-alike that was there all along (twin bowls, repeated boxes) is no evidence of motion.
fn pixel_matches(f: u32, i: u32, x: i32, y: i32, moved: bool) -> bool {
    if (x < 0 || y < 0 || x >= i32(p.w) || y >= i32(p.h)) { return false; }
    let j = u32(y) * p.w + u32(x);
    let v = colour(f, j);
    if (!close(v, colour(0u, i))) { return false; }
    return !moved || !close(v, colour(0u, j));
}

struct Box {
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
}

fn region_box(k: u32) -> Box {
    let t = k * 8u;
    return Box(u32(f32(table[t])), u32(f32(table[t + 1u])), min(u32(f32(table[t + 2u])), p.w),
               min(u32(f32(table[t + 3u])), p.h));
}

// Sampled pixels of region k that show in frame f displaced by (dx, dy); with `all_sampled`,
// every sampled pixel counts (the region's size on the lattice).
fn count_matches(k: u32, f: u32, dx: i32, dy: i32, all_sampled: bool) -> u32 {
    let b = region_box(k);
    let want = f32(k + 1u);
    var n = 0u;
    for (var y = b.y0; y < b.y1; y += p.step) {
        for (var x = b.x0; x < b.x1; x += p.step) {
            if (f32(labels[y * p.w + x]) == want
                && (all_sampled || pixel_matches(f, y * p.w + x, i32(x) + dx, i32(y) + dy,
                                                 dx != 0 || dy != 0))) {
                n += 1u;
            }
        }
    }
    return n;
}

// Pass 1, one invocation per (frame, region): the in-place count (pixels unchanged from x0), and
// whether the region is still in place (at least `still_fraction` of its sampled pixels).
@compute @workgroup_size(WG)
fn region_still(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let o = linear_index(wg, nwg, lid);
    if (o >= p.frames * p.regions) { return; }
    let k = o % p.regions;
    let f = o / p.regions;
    let n = count_matches(k, f, 0, 0, false);
    let total = count_matches(k, f, 0, 0, true);
    in_place[2u * o] = n;
    in_place[2u * o + 1u] = select(0u, 1u, total > 0u && f32(n) >= p.still_fraction * f32(total));
}

const NONE: u32 = 0xffffffffu;

fn dist2(di: u32) -> u32 {
    let ix = i32(di % p.side) - i32(p.radius);
    let iy = i32(di / p.side) - i32(p.radius);
    return u32(ix * ix + iy * iy);
}

// The search's order: more matched pixels first, then the smaller displacement, then the lower
// index, so the best displacement is unique and the same whatever order rows are reduced in.
fn better(n: u32, di: u32, best_n: u32, best_di: u32) -> bool {
    if (best_di == NONE) { return true; }
    if (n != best_n) { return n > best_n; }
    let a = dist2(di);
    let b = dist2(best_di);
    if (a != b) { return a < b; }
    return di < best_di;
}

fn searched(f: u32, k: u32) -> bool {
    let last = p.frames - 1u;
    return in_place[2u * (f * p.regions + k) + 1u] == 0u
        && in_place[2u * (last * p.regions + k) + 1u] == 0u;
}

// Pass 2, one invocation per (frame, region, displacement row): the best nonzero displacement of
// that row. A region still in place in this frame or in the last one is not searched (its
// displacement is zero either way): only regions that left are, which keeps the search cheap,
// and padded table rows (empty boxes) end at once.
@compute @workgroup_size(WG)
fn region_rows(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let o = linear_index(wg, nwg, lid);
    if (o >= p.frames * p.regions * p.side) { return; }
    let iy = o % p.side;
    let here = o / p.side;
    let k = here % p.regions;
    let f = here / p.regions;
    var best_n = 0u;
    var best_di = NONE;
    if (searched(f, k)) {
        let s = i32(p.step);
        let dy = (i32(iy) - i32(p.radius)) * s;
        for (var ix = 0u; ix < p.side; ix++) {
            let dx = (i32(ix) - i32(p.radius)) * s;
            if (dx == 0 && dy == 0) { continue; }
            let di = iy * p.side + ix;
            let n = count_matches(k, f, dx, dy, false);
            if (better(n, di, best_n, best_di)) {
                best_n = n;
                best_di = di;
            }
        }
    }
    rows[2u * o] = best_n;
    rows[2u * o + 1u] = best_di;
}

// Pass 3, one invocation per (frame, region): zero displacement (the in-place count) against the
// rows' bests. Output [T, K, 3]: in-place count, best count, best displacement index.
@compute @workgroup_size(WG)
fn region_best(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let here = linear_index(wg, nwg, lid);
    if (here >= p.frames * p.regions) { return; }
    let still = in_place[2u * here];
    var best_n = still;
    var best_di = p.radius * p.side + p.radius;
    for (var iy = 0u; iy < p.side; iy++) {
        let r = here * p.side + iy;
        let di = rows[2u * r + 1u];
        if (di != NONE && better(rows[2u * r], di, best_n, best_di)) {
            best_n = rows[2u * r];
            best_di = di;
        }
    }
    best[3u * here] = f32(still);
    best[3u * here + 1u] = f32(best_n);
    best[3u * here + 2u] = f32(best_di);
}
