// Connected-component labelling by union-find with atomics (one pass of unions over the right
// and down edges of every pixel, then path compression). Two 4-neighbours are joined when every
// channel differs by at most `thresh`; with `skip_zero`, pixels whose channels are all 0 are
// background (label 0) and join nothing. Labels are 1 + the smallest row-major pixel index of
// the component within its image, so they are deterministic and match the CPU reference.

struct Params {
    images: u32,
    channels: u32,
    h: u32,
    w: u32,
    thresh: f32,
    skip_zero: u32,
    _pad0: u32,
    _pad1: u32,
}

const NONE: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> p: Params;

override WG: u32 = 256u;

@group(0) @binding(1) var<storage, read> img: array<elem>;
@group(0) @binding(2) var<storage, read_write> labels: array<u32>;
@group(0) @binding(3) var<storage, read_write> parent: array<atomic<u32>>;

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

fn total() -> u32 {
    return p.images * p.h * p.w;
}

// Channel c of global pixel i (image-major, then channel planes).
fn value(i: u32, c: u32) -> f32 {
    let hw = p.h * p.w;
    let b = i / hw;
    return f32(img[(b * p.channels + c) * hw + i % hw]);
}

fn foreground(i: u32) -> bool {
    if (p.skip_zero == 0u) { return true; }
    for (var c = 0u; c < p.channels; c++) {
        if (value(i, c) != 0.0) { return true; }
    }
    return false;
}

fn joined(a: u32, b: u32) -> bool {
    if (!foreground(a) || !foreground(b)) { return false; }
    for (var c = 0u; c < p.channels; c++) {
        if (abs(value(a, c) - value(b, c)) > p.thresh) { return false; }
    }
    return true;
}

// Parents only ever decrease and start at the pixel itself, so this walk ends.
fn find(x: u32) -> u32 {
    var r = x;
    loop {
        let q = atomicLoad(&parent[r]);
        if (q == r || q >= total()) { break; }
        r = q;
    }
    return r;
}

fn unite(a0: u32, b0: u32) {
    var a = find(a0);
    var b = find(b0);
    loop {
        if (a == b) { break; }
        if (a < b) {
            let old = atomicMin(&parent[b], a);
            if (old == b) { break; }
            b = find(old);
        } else {
            let old = atomicMin(&parent[a], b);
            if (old == a) { break; }
            a = find(old);
        }
    }
}

@compute @workgroup_size(WG)
fn init(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= total()) { return; }
    atomicStore(&parent[i], select(NONE, i, foreground(i)));
}

@compute @workgroup_size(WG)
fn merge(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= total()) { return; }
    let r = i % (p.h * p.w);
    let x = r % p.w;
    let y = r / p.w;
    if (x + 1u < p.w && joined(i, i + 1u)) { unite(i, i + 1u); }
    if (y + 1u < p.h && joined(i, i + p.w)) { unite(i, i + p.w); }
}

@compute @workgroup_size(WG)
fn flatten(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= total()) { return; }
    if (atomicLoad(&parent[i]) == NONE) {
        labels[i] = 0u;
        return;
    }
    let root = find(i);
    let hw = p.h * p.w;
    labels[i] = root - (i / hw) * hw + 1u;
}
