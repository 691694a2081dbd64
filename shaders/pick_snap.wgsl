// Pick snap: moves a pick that misses the object it was meant to grasp onto it.
//
// The object a pick-and-place carries leaves its place, so around the pick the pixels where the
// first frame and the last differ by more than `threshold` (summed over RGB) are that object as
// it stood. A pick whose pixel is one of them stays; otherwise it moves to the centre of the
// nearest one within `radius` (the first in row-major order at equal distance), or stays where
// none is. One invocation per clip: the window is at most a few hundred pixels.

struct Params {
    clips: u32,
    h: u32,
    w: u32,
    side: u32,
    radius: f32,
    threshold: f32,
    _pad0: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> first: array<elem>;
@group(0) @binding(2) var<storage, read> last: array<elem>;
@group(0) @binding(3) var<storage, read> picks: array<elem>;
@group(0) @binding(4) var<storage, read_write> snapped: array<f32>;

override WG: u32 = 64u;

fn changed(base: u32, x: u32, y: u32) -> bool {
    var d = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let i = base + (c * p.h + y) * p.w + x;
        d += abs(f32(first[i]) - f32(last[i]));
    }
    return d > p.threshold;
}

@compute @workgroup_size(WG)
fn pick_snap(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let clip = gid.x + gid.y * nwg.x * WG;
    if (clip >= p.clips) {
        return;
    }
    let base = clip * 3u * p.h * p.w;
    let u = f32(picks[2u * clip]);
    let v = f32(picks[2u * clip + 1u]);
    var best = vec2<f32>(u, v);
    let pi = i32(floor(u));
    let pj = i32(floor(v));
    let inside = pi >= 0 && pj >= 0 && pi < i32(p.w) && pj < i32(p.h);
    if (!(inside && changed(base, u32(pi), u32(pj)))) {
        let ox = i32(floor(u - p.radius));
        let oy = i32(floor(v - p.radius));
        var best_d = p.radius * p.radius;
        for (var k = 0u; k < p.side * p.side; k++) {
            let i = ox + i32(k % p.side);
            let j = oy + i32(k / p.side);
            if (i < 0 || j < 0 || i >= i32(p.w) || j >= i32(p.h)) {
                continue;
            }
            let cx = f32(i) + 0.5;
            let cy = f32(j) + 0.5;
            let d = (cx - u) * (cx - u) + (cy - v) * (cy - v);
            if (d < best_d && changed(base, u32(i), u32(j))) {
                best_d = d;
                best = vec2<f32>(cx, cy);
            }
        }
    }
    snapped[2u * clip] = best.x;
    snapped[2u * clip + 1u] = best.y;
}
