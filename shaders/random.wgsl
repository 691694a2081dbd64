// Counter-based noise: Philox 4x32-10 and Box-Muller. The stream mapping is documented in
// src/ops/random.rs and mirrored bit-exactly by its CPU reference:
//   stream element e = word (e % 4) of Philox(key = (seed_lo, seed_hi),
//                                           counter = (b_lo, b_hi, offset_lo, offset_hi)),
//   b = e / 4 as a 64-bit block index.
// One invocation computes one Philox block and stores its four values.

struct Params {
    // Elements this dispatch writes.
    n: u32,
    // Index of the first written element within the bound output range.
    out_base: u32,
    // Stream position of that element: 64-bit block index and lane (0..3) within the block.
    block_lo: u32,
    block_hi: u32,
    lane: u32,
    _pad0: u32,
    key: vec2<u32>,
    offset: vec2<u32>,
    _pad1: vec2<u32>,
}

@group(0) @binding(0) var<uniform> p: Params;

override WG: u32 = 256u;

const PHILOX_M0: u32 = 0xD2511F53u;
const PHILOX_M1: u32 = 0xCD9E8D57u;
const PHILOX_W0: u32 = 0x9E3779B9u;
const PHILOX_W1: u32 = 0xBB67AE85u;

// High 32 bits of a 32x32 product from 16-bit halves: WGSL has no 64-bit integers.
fn mulhi(a: u32, b: u32) -> u32 {
    let al = a & 0xFFFFu;
    let ah = a >> 16u;
    let bl = b & 0xFFFFu;
    let bh = b >> 16u;
    let ll = al * bl;
    let lh = al * bh;
    let hl = ah * bl;
    let mid = (ll >> 16u) + (lh & 0xFFFFu) + (hl & 0xFFFFu);
    return ah * bh + (lh >> 16u) + (hl >> 16u) + (mid >> 16u);
}

fn philox(counter: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = counter;
    var k = key;
    for (var r = 0u; r < 10u; r++) {
        let hi0 = mulhi(PHILOX_M0, c.x);
        let lo0 = PHILOX_M0 * c.x;
        let hi1 = mulhi(PHILOX_M1, c.z);
        let lo1 = PHILOX_M1 * c.z;
        c = vec4<u32>(hi1 ^ c.y ^ k.x, lo1, hi0 ^ c.w ^ k.y, lo0);
        k += vec2<u32>(PHILOX_W0, PHILOX_W1);
    }
    return c;
}

// Counter of the t-th block after the dispatch's first one (64-bit add with carry).
fn block_counter(t: u32) -> vec4<u32> {
    let lo = p.block_lo + t;
    let carry = select(0u, 1u, lo < t);
    return vec4<u32>(lo, p.block_hi + carry, p.offset.x, p.offset.y);
}

// Odd multiples of 2^-24 from the top 23 bits: exact in f32, never 0 or 1, so log stays finite.
fn unit_open(w: u32) -> f32 {
    return f32(((w >> 9u) << 1u) | 1u) * 5.9604644775390625e-8;
}

// Four normals from four words: pairs (w0, w1) and (w2, w3) give (r cos, r sin). The angle is in
// (-pi, pi), where GPU sin/cos are specified most tightly.
fn box_muller(w: vec4<u32>) -> vec4<f32> {
    let r = sqrt(-2.0 * log(vec2<f32>(unit_open(w.x), unit_open(w.z))));
    let theta = (vec2<f32>(unit_open(w.y), unit_open(w.w)) - 0.5) * 6.2831853071795865;
    return vec4<f32>(r.x * cos(theta.x), r.x * sin(theta.x), r.y * cos(theta.y), r.y * sin(theta.y));
}

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

// Aligned fast path (lane 0, whole blocks): one vec4 store per block.
@group(0) @binding(1) var<storage, read_write> out4: array<elem4>;

@compute @workgroup_size(WG)
fn normal4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let t = linear_index(wg, nwg, lid);
    if (t >= p.n / 4u) { return; }
    out4[p.out_base / 4u + t] = elem4(box_muller(philox(block_counter(t), p.key)));
}

// General path: any start lane and any count; each lane is stored only if it falls in range.
@group(0) @binding(1) var<storage, read_write> out1: array<elem>;

@compute @workgroup_size(WG)
fn normal(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let t = linear_index(wg, nwg, lid);
    if (t >= (p.lane + p.n + 3u) / 4u) { return; }
    let z = box_muller(philox(block_counter(t), p.key));
    for (var l = 0u; l < 4u; l++) {
        let j = 4u * t + l;
        if (j >= p.lane && j - p.lane < p.n) {
            out1[p.out_base + j - p.lane] = elem(z[l]);
        }
    }
}

// Raw Philox words, so tests can compare the generator bit for bit.
@group(0) @binding(1) var<storage, read_write> bits4: array<vec4<u32>>;

@compute @workgroup_size(WG)
fn raw4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let t = linear_index(wg, nwg, lid);
    if (t >= p.n / 4u) { return; }
    bits4[p.out_base / 4u + t] = philox(block_counter(t), p.key);
}

@group(0) @binding(1) var<storage, read_write> bits1: array<u32>;

@compute @workgroup_size(WG)
fn raw(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let t = linear_index(wg, nwg, lid);
    if (t >= (p.lane + p.n + 3u) / 4u) { return; }
    let w = philox(block_counter(t), p.key);
    for (var l = 0u; l < 4u; l++) {
        let j = 4u * t + l;
        if (j >= p.lane && j - p.lane < p.n) {
            bits1[p.out_base + j - p.lane] = w[l];
        }
    }
}
