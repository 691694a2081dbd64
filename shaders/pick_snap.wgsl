// Pick snap: moves a pick that misses the object it was meant to grasp onto it.
//
// The object a pick-and-place carries leaves its place, so around the pick the pixels where the
// first frame and the last differ by more than `threshold` (summed over RGB) are that object as
// it stood. A suction cup needs the object under it, not its edge, so a pick stays only on an
// interior pixel (changed, and so are its four neighbours); otherwise it moves to the centre of
// the nearest interior pixel within `radius`, else of the nearest changed one, else stays (the
// first in row-major order at equal distance). One invocation per clip: the window is at most
// a few hundred pixels.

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

fn changed(base: u32, x: i32, y: i32) -> bool {
    if (x < 0 || y < 0 || x >= i32(p.w) || y >= i32(p.h)) {
        return false;
    }
    var d = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let i = base + (c * p.h + u32(y)) * p.w + u32(x);
        d += abs(f32(first[i]) - f32(last[i]));
    }
    return d > p.threshold;
}

fn interior(base: u32, x: i32, y: i32) -> bool {
    return changed(base, x, y) && changed(base, x - 1, y) && changed(base, x + 1, y)
        && changed(base, x, y - 1) && changed(base, x, y + 1);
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
    if (!interior(base, pi, pj)) {
        let ox = i32(floor(u - p.radius));
        let oy = i32(floor(v - p.radius));
        var best_inner = p.radius * p.radius;
        var best_edge = p.radius * p.radius;
        var inner = vec2<f32>(u, v);
        var edge = vec2<f32>(u, v);
        var found_inner = false;
        for (var k = 0u; k < p.side * p.side; k++) {
            let i = ox + i32(k % p.side);
            let j = oy + i32(k / p.side);
            let cx = f32(i) + 0.5;
            let cy = f32(j) + 0.5;
            let d = (cx - u) * (cx - u) + (cy - v) * (cy - v);
            if (d < best_edge && changed(base, i, j)) {
                best_edge = d;
                edge = vec2<f32>(cx, cy);
            }
            if (d < best_inner && interior(base, i, j)) {
                best_inner = d;
                inner = vec2<f32>(cx, cy);
                found_inner = true;
            }
        }
        best = select(edge, inner, found_inner);
    }
    snapped[2u * clip] = best.x;
    snapped[2u * clip + 1u] = best.y;
}
