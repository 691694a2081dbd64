// Normalisation family: group norm (image, clip), layer norm, RMS norm.
//
// Every op is phrased as "rows": a row is the set of elements sharing one statistic. A row is
// `frames` contiguous segments of `seg` elements, consecutive segments `groups * seg` apart
// (frames = 1 except for clip group norm, whose statistics span all frames). Row r starts at
// outer * frames * groups * seg + g * seg with outer = r / groups, g = r % groups, and its element
// at segment offset o has channel g * cpg + o / spatial (the index into gamma and beta).
// Layer and RMS norm are rows with groups = 1, frames = 1, spatial = 1, cpg = seg = D.
//
// A row is cut into `splits` chunks of `chunk` elements, one workgroup each. With one chunk,
// `fused` computes the statistics and applies them in one dispatch. Otherwise `partial` writes
// per-chunk (count, mean, M2) to scratch, `combine` merges them per row into (mean, rstd), and
// `apply` normalises each chunk. Statistics are f32 and never use E[x^2] - E[x]^2: each thread
// folds its values in with Chan's pairwise update, and so do the workgroup and row reductions.
//
// Entry points ending in 4 read and write vec4s; the host picks them when seg % 4 == 0, which
// makes every segment start, stride and chunk boundary a multiple of 4.

struct Params {
    rows: u32,
    groups: u32,
    cpg: u32,
    spatial: u32,
    frames: u32,
    seg: u32,
    len: u32,
    splits: u32,
    chunk: u32,
    eps: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;

override WG: u32 = 64u;
override RMS: bool = false;
override HAS_GAMMA: bool = false;
override HAS_BETA: bool = false;
override SILU: bool = false;

// Reduction scratch sized for the largest workgroup the host will choose.
const MAX_WG: u32 = 256u;
var<workgroup> red_n: array<f32, MAX_WG>;
var<workgroup> red_mean: array<f32, MAX_WG>;
var<workgroup> red_m2: array<f32, MAX_WG>;

struct Stat {
    n: f32,
    mean: f32,
    m2: f32,
}

// Chan et al.'s merge of two (count, mean, sum of squared deviations) summaries.
fn merge(a: Stat, b: Stat) -> Stat {
    let n = a.n + b.n;
    if (b.n == 0.0) {
        return a;
    }
    let d = b.mean - a.mean;
    let wb = b.n / n;
    return Stat(n, a.mean + d * wb, a.m2 + b.m2 + d * d * a.n * wb);
}

// A vec4 summarised exactly (centred within itself) before it joins the running statistics.
fn stat4(v: vec4<f32>) -> Stat {
    let m = (v.x + v.y + v.z + v.w) * 0.25;
    let d = v - vec4<f32>(m);
    return Stat(4.0, m, dot(d, d));
}

fn wg_reduce(lid: u32, s: Stat) -> Stat {
    red_n[lid] = s.n;
    red_mean[lid] = s.mean;
    red_m2[lid] = s.m2;
    workgroupBarrier();
    for (var step = WG / 2u; step > 0u; step = step / 2u) {
        if (lid < step) {
            let m = merge(Stat(red_n[lid], red_mean[lid], red_m2[lid]),
                          Stat(red_n[lid + step], red_mean[lid + step], red_m2[lid + step]));
            red_n[lid] = m.n;
            red_mean[lid] = m.mean;
            red_m2[lid] = m.m2;
        }
        workgroupBarrier();
    }
    return Stat(red_n[0], red_mean[0], red_m2[0]);
}

// (mean, rstd) of a row; RMS norm uses no mean and divides by the root mean square.
fn finalize(s: Stat) -> vec2<f32> {
    let n = max(s.n, 1.0);
    if (RMS) {
        let ms = s.m2 / n + s.mean * s.mean;
        return vec2<f32>(0.0, inverseSqrt(ms + p.eps));
    }
    return vec2<f32>(s.mean, inverseSqrt(max(s.m2 / n, 0.0) + p.eps));
}

// One workgroup's share of a row: elements [k0, k1) of the row's logical index space.
struct Chunk {
    row: u32,
    base: u32,
    g: u32,
    k0: u32,
    k1: u32,
}

fn workgroup_index(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
}

fn chunk_of(w: u32) -> Chunk {
    let row = w / p.splits;
    let outer = row / p.groups;
    let g = row % p.groups;
    let k0 = (w % p.splits) * p.chunk;
    let k1 = min(p.len, k0 + p.chunk);
    return Chunk(row, outer * p.frames * p.groups * p.seg + g * p.seg, g, k0, k1);
}

// Buffer index of the first element of frame f, minus f * seg, so that index = origin + k.
fn frame_origin(c: Chunk, f: u32) -> u32 {
    return c.base + f * (p.groups - 1u) * p.seg;
}

@group(0) @binding(1) var<storage, read> x: array<elem>;
@group(0) @binding(2) var<storage, read> gamma: array<elem>;
@group(0) @binding(3) var<storage, read> beta: array<elem>;
@group(0) @binding(4) var<storage, read_write> y: array<elem>;

// The vec4 views share binding numbers with the scalar ones; no entry point uses both.
@group(0) @binding(1) var<storage, read> x4: array<elem4>;
@group(0) @binding(4) var<storage, read_write> y4: array<elem4>;

// Split path: `partial` writes (n, mean, M2) per chunk; `combine` writes (mean, rstd) per row.
@group(0) @binding(2) var<storage, read_write> part_out: array<f32>;
@group(0) @binding(1) var<storage, read> part_in: array<f32>;
@group(0) @binding(2) var<storage, read_write> stats_out: array<f32>;
@group(0) @binding(5) var<storage, read> stats_in: array<f32>;

fn affine(v: f32, channel: u32, ms: vec2<f32>) -> f32 {
    var t = (v - ms.x) * ms.y;
    if (HAS_GAMMA) {
        t = t * f32(gamma[channel]);
    }
    if (HAS_BETA) {
        t = t + f32(beta[channel]);
    }
    if (SILU) {
        t = t / (1.0 + exp(-t));
    }
    return t;
}

fn channel(c: Chunk, offset: u32) -> u32 {
    return c.g * p.cpg + offset / p.spatial;
}

fn affine4(v: vec4<f32>, c: Chunk, offset: u32, ms: vec2<f32>) -> vec4<f32> {
    if (p.spatial % 4u == 0u) {
        let ch = channel(c, offset);
        return vec4<f32>(affine(v.x, ch, ms), affine(v.y, ch, ms), affine(v.z, ch, ms),
                         affine(v.w, ch, ms));
    }
    return vec4<f32>(affine(v.x, channel(c, offset), ms), affine(v.y, channel(c, offset + 1u), ms),
                     affine(v.z, channel(c, offset + 2u), ms), affine(v.w, channel(c, offset + 3u), ms));
}

fn first_frame(c: Chunk) -> u32 {
    return c.k0 / p.seg;
}

// Scalar statistics of this thread's elements of chunk c.
fn thread_stats(c: Chunk, lid: u32) -> Stat {
    var s = Stat(0.0, 0.0, 0.0);
    for (var f = first_frame(c); f * p.seg < c.k1; f++) {
        let origin = frame_origin(c, f);
        let hi = min(c.k1, (f + 1u) * p.seg);
        for (var k = max(c.k0, f * p.seg) + lid; k < hi; k += WG) {
            s = merge(s, Stat(1.0, f32(x[origin + k]), 0.0));
        }
    }
    return s;
}

fn thread_stats4(c: Chunk, lid: u32) -> Stat {
    var s = Stat(0.0, 0.0, 0.0);
    for (var f = first_frame(c); f * p.seg < c.k1; f++) {
        let origin = frame_origin(c, f);
        let hi = min(c.k1, (f + 1u) * p.seg) / 4u;
        for (var k4 = max(c.k0, f * p.seg) / 4u + lid; k4 < hi; k4 += WG) {
            s = merge(s, stat4(vec4<f32>(x4[origin / 4u + k4])));
        }
    }
    return s;
}

fn apply_chunk(c: Chunk, lid: u32, ms: vec2<f32>) {
    for (var f = first_frame(c); f * p.seg < c.k1; f++) {
        let origin = frame_origin(c, f);
        let hi = min(c.k1, (f + 1u) * p.seg);
        for (var k = max(c.k0, f * p.seg) + lid; k < hi; k += WG) {
            y[origin + k] = elem(affine(f32(x[origin + k]), channel(c, k - f * p.seg), ms));
        }
    }
}

fn apply_chunk4(c: Chunk, lid: u32, ms: vec2<f32>) {
    for (var f = first_frame(c); f * p.seg < c.k1; f++) {
        let origin = frame_origin(c, f);
        let hi = min(c.k1, (f + 1u) * p.seg) / 4u;
        for (var k4 = max(c.k0, f * p.seg) / 4u + lid; k4 < hi; k4 += WG) {
            let i = origin / 4u + k4;
            y4[i] = elem4(affine4(vec4<f32>(x4[i]), c, k4 * 4u - f * p.seg, ms));
        }
    }
}

fn total_chunks() -> u32 {
    return p.rows * p.splits;
}

@compute @workgroup_size(WG)
fn fused(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let w = workgroup_index(wg, nwg);
    if (w >= total_chunks()) { return; }
    let c = chunk_of(w);
    let ms = finalize(wg_reduce(lid, thread_stats(c, lid)));
    apply_chunk(c, lid, ms);
}

@compute @workgroup_size(WG)
fn fused4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let w = workgroup_index(wg, nwg);
    if (w >= total_chunks()) { return; }
    let c = chunk_of(w);
    let ms = finalize(wg_reduce(lid, thread_stats4(c, lid)));
    apply_chunk4(c, lid, ms);
}

fn write_partial(w: u32, lid: u32, s: Stat) {
    if (lid == 0u) {
        part_out[w * 3u] = s.n;
        part_out[w * 3u + 1u] = s.mean;
        part_out[w * 3u + 2u] = s.m2;
    }
}

@compute @workgroup_size(WG)
fn partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let w = workgroup_index(wg, nwg);
    if (w >= total_chunks()) { return; }
    write_partial(w, lid, wg_reduce(lid, thread_stats(chunk_of(w), lid)));
}

@compute @workgroup_size(WG)
fn partial4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let w = workgroup_index(wg, nwg);
    if (w >= total_chunks()) { return; }
    write_partial(w, lid, wg_reduce(lid, thread_stats4(chunk_of(w), lid)));
}

// One thread per row: merges the row's chunk summaries in order.
@compute @workgroup_size(WG)
fn combine(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let row = workgroup_index(wg, nwg) * WG + lid;
    if (row >= p.rows) { return; }
    var s = Stat(0.0, 0.0, 0.0);
    for (var j = 0u; j < p.splits; j++) {
        let at = (row * p.splits + j) * 3u;
        s = merge(s, Stat(part_in[at], part_in[at + 1u], part_in[at + 2u]));
    }
    let ms = finalize(s);
    stats_out[row * 2u] = ms.x;
    stats_out[row * 2u + 1u] = ms.y;
}

fn row_stats(c: Chunk) -> vec2<f32> {
    return vec2<f32>(stats_in[c.row * 2u], stats_in[c.row * 2u + 1u]);
}

@compute @workgroup_size(WG)
fn apply(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let w = workgroup_index(wg, nwg);
    if (w >= total_chunks()) { return; }
    let c = chunk_of(w);
    apply_chunk(c, lid, row_stats(c));
}

@compute @workgroup_size(WG)
fn apply4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let w = workgroup_index(wg, nwg);
    if (w >= total_chunks()) { return; }
    let c = chunk_of(w);
    apply_chunk4(c, lid, row_stats(c));
}
