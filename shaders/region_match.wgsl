// Region-level matching: for every x0 colour region k, frame f and displacement d on a lattice of
// step `step`, count the region's sampled pixels p (every `step`-th pixel of its bounding box
// that carries its label) whose colour in frame f at p + d is within `thresh` of the region's
// mean colour on every channel. Out-of-frame targets count as no match.
//
// One invocation per output element (f, k, d), looping over the region's sampled box: regions
// of flat-coloured objects are small, and the displacement axis is what makes the work parallel.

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
    _pad1: f32,
    _pad2: f32,
    _pad3: f32,
}

@group(0) @binding(0) var<uniform> p: Params;

override WG: u32 = 64u;

// Frames [T, 3, H, W]; labels [H, W] with 0 = no region and k + 1 = region k; region table
// [K, 8] as (x0, y0, x1, y1 of the half-open bounding box, r, g, b, unused).
@group(0) @binding(1) var<storage, read> frames: array<elem>;
@group(0) @binding(2) var<storage, read> labels: array<elem>;
@group(0) @binding(3) var<storage, read> table: array<elem>;
@group(0) @binding(4) var<storage, read_write> counts: array<elem>;

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

fn colour_matches(f: u32, x: i32, y: i32, c: vec3<f32>) -> bool {
    if (x < 0 || y < 0 || x >= i32(p.w) || y >= i32(p.h)) { return false; }
    let hw = p.h * p.w;
    let i = u32(y) * p.w + u32(x);
    let base = f * 3u * hw + i;
    let v = vec3<f32>(f32(frames[base]), f32(frames[base + hw]), f32(frames[base + 2u * hw]));
    let d = abs(v - c);
    return max(d.x, max(d.y, d.z)) <= p.thresh;
}

@compute @workgroup_size(WG)
fn region_match(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let o = linear_index(wg, nwg, lid);
    let d_count = p.side * p.side;
    if (o >= p.frames * p.regions * d_count) { return; }
    let di = o % d_count;
    let k = (o / d_count) % p.regions;
    let f = o / (d_count * p.regions);
    let s = i32(p.step);
    let dx = (i32(di % p.side) - i32(p.radius)) * s;
    let dy = (i32(di / p.side) - i32(p.radius)) * s;
    let t = k * 8u;
    let x0 = u32(f32(table[t]));
    let y0 = u32(f32(table[t + 1u]));
    let x1 = min(u32(f32(table[t + 2u])), p.w);
    let y1 = min(u32(f32(table[t + 3u])), p.h);
    let c = vec3<f32>(f32(table[t + 4u]), f32(table[t + 5u]), f32(table[t + 6u]));
    let want = f32(k + 1u);
    var n = 0u;
    for (var y = y0; y < y1; y += p.step) {
        for (var x = x0; x < x1; x += p.step) {
            if (f32(labels[y * p.w + x]) == want
                && colour_matches(f, i32(x) + dx, i32(y) + dy, c)) {
                n += 1u;
            }
        }
    }
    counts[o] = elem(f32(n));
}
