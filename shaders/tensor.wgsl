// Data-movement and small model ops. Storage is `elem` (f32 or f16) except where an entry point
// names its types: `cast_*` moves raw bit patterns through `array<u32>` so one f32 instantiation
// serves both directions without SHADER_F16, and `gather` reads its ids as `array<u32>`.
// Every entry point has its own uniform block at binding 0 and its own storage bindings; they
// reuse binding numbers, which is allowed because no entry point uses two sets.

override WG: u32 = 64u;

fn linear_index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
}

// Uniform arrays need 16-byte elements, so rank-8 tables travel as two vec4s.
fn dim_at(a: array<vec4<u32>, 2>, i: u32) -> u32 {
    return a[i / 4u][i % 4u];
}

// ---------------------------------------------------------------------------------------------
// Nearest 2x upsample of the last two dims. One invocation per input pixel writes its 2x2 block,
// so each input is read once.

struct UpsampleParams {
    n: u32, // input elements
    h: u32,
    w: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> up: UpsampleParams;
@group(0) @binding(1) var<storage, read> up_x: array<elem>;
@group(0) @binding(2) var<storage, read_write> up_y: array<elem>;

@compute @workgroup_size(WG)
fn upsample2x(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= up.n) { return; }
    let hw = up.h * up.w;
    let plane = i / hw;
    let r = i % hw;
    let row = r / up.w;
    let col = r % up.w;
    let w2 = 2u * up.w;
    let o = plane * 4u * hw + 2u * row * w2 + 2u * col;
    let v = up_x[i];
    up_y[o] = v;
    up_y[o + 1u] = v;
    up_y[o + w2] = v;
    up_y[o + w2 + 1u] = v;
}

// W % 4 == 0: four input pixels of a row per invocation, read and written as vec4s (lavapipe
// pays per scalar load; on GPUs it means fewer, wider transactions).
@group(0) @binding(1) var<storage, read> up4_x: array<elem4>;
@group(0) @binding(2) var<storage, read_write> up4_y: array<elem4>;

@compute @workgroup_size(WG)
fn upsample2x_vec4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let i4 = linear_index(wg, nwg, lid);
    if (i4 >= up.n / 4u) { return; }
    let i = 4u * i4;
    let hw = up.h * up.w;
    let plane = i / hw;
    let r = i % hw;
    let row = r / up.w;
    let col = r % up.w;
    let w2 = 2u * up.w;
    let o4 = (plane * 4u * hw + 2u * row * w2 + 2u * col) / 4u;
    let v = up4_x[i4];
    let left = v.xxyy;
    let right = v.zzww;
    up4_y[o4] = left;
    up4_y[o4 + 1u] = right;
    up4_y[o4 + w2 / 4u] = left;
    up4_y[o4 + w2 / 4u + 1u] = right;
}

// ---------------------------------------------------------------------------------------------
// Concat of two tensors along one axis. Both are seen as [outer, len] rows with len = dim * inner
// (everything after the axis is contiguous), so any rank and axis reduce to one row split.

struct ConcatParams {
    n: u32,  // output elements
    la: u32, // row length of a
    lb: u32, // row length of b
    _pad: u32,
}

@group(0) @binding(0) var<uniform> cat: ConcatParams;
@group(0) @binding(1) var<storage, read> cat_a: array<elem>;
@group(0) @binding(2) var<storage, read> cat_b: array<elem>;
@group(0) @binding(3) var<storage, read_write> cat_y: array<elem>;

@compute @workgroup_size(WG)
fn concat(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= cat.n) { return; }
    let l = cat.la + cat.lb;
    let row = i / l;
    let col = i % l;
    if (col < cat.la) {
        cat_y[i] = cat_a[row * cat.la + col];
    } else {
        cat_y[i] = cat_b[row * cat.lb + (col - cat.la)];
    }
}

// Row lengths multiples of 4: the same split on vec4s (the params are then in vec4 units, and
// n is the row count). The grid is 2-D, x along a row and y/z (folded) over rows, so no
// invocation divides: lavapipe has no vector integer division and runs it lane by lane.
@group(0) @binding(1) var<storage, read> cat4_a: array<elem4>;
@group(0) @binding(2) var<storage, read> cat4_b: array<elem4>;
@group(0) @binding(3) var<storage, read_write> cat4_y: array<elem4>;

@compute @workgroup_size(WG)
fn concat_vec4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let col = wg.x * WG + lid;
    let row = wg.y + wg.z * nwg.y;
    let l = cat.la + cat.lb;
    if (row >= cat.n || col >= l) { return; }
    let i = row * l + col;
    if (col < cat.la) {
        cat4_y[i] = cat4_a[row * cat.la + col];
    } else {
        cat4_y[i] = cat4_b[row * cat.lb + (col - cat.la)];
    }
}

// ---------------------------------------------------------------------------------------------
// Slice [start, end) of one axis, with the same [outer, len] row view as concat.

struct SliceParams {
    n: u32,     // output elements
    l_out: u32, // output row length
    l_in: u32,  // input row length
    start: u32, // start * inner
}

@group(0) @binding(0) var<uniform> sl: SliceParams;
@group(0) @binding(1) var<storage, read> sl_x: array<elem>;
@group(0) @binding(2) var<storage, read_write> sl_y: array<elem>;

@compute @workgroup_size(WG)
fn slice(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= sl.n) { return; }
    let row = i / sl.l_out;
    let col = i % sl.l_out;
    sl_y[i] = sl_x[row * sl.l_in + sl.start + col];
}

// Row lengths and start multiples of 4: the same copy on vec4s (params in vec4 units).
@group(0) @binding(1) var<storage, read> sl4_x: array<elem4>;
@group(0) @binding(2) var<storage, read_write> sl4_y: array<elem4>;

@compute @workgroup_size(WG)
fn slice_vec4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= sl.n) { return; }
    let row = i / sl.l_out;
    let col = i % sl.l_out;
    sl4_y[i] = sl4_x[row * sl.l_in + sl.start + col];
}

// ---------------------------------------------------------------------------------------------
// Permute: one invocation per output element gathers from the input. The host has already
// dropped size-1 dims and merged dims that stay adjacent, so `rank` is usually 2 or 3.

struct PermuteParams {
    n: u32,
    rank: u32,
    _pad0: u32,
    _pad1: u32,
    out_shape: array<vec4<u32>, 2>,
    in_strides: array<vec4<u32>, 2>, // input stride of each output dim
}

@group(0) @binding(0) var<uniform> pm: PermuteParams;
@group(0) @binding(1) var<storage, read> pm_x: array<elem>;
@group(0) @binding(2) var<storage, read_write> pm_y: array<elem>;

@compute @workgroup_size(WG)
fn permute(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= pm.n) { return; }
    var rem = i;
    var src = 0u;
    for (var d = i32(pm.rank) - 1; d >= 0; d--) {
        let size = dim_at(pm.out_shape, u32(d));
        src += (rem % size) * dim_at(pm.in_strides, u32(d));
        rem = rem / size;
    }
    pm_y[i] = pm_x[src];
}

// Batched transpose [batch, rows, cols] -> [batch, cols, rows] with rows and cols multiples of
// 4 (what NCHW <-> NHWC coalesces to): each invocation moves a 4x4 block in registers, four vec4
// loads and four vec4 stores instead of sixteen scalar gathers, with no workgroup memory (slow on
// lavapipe, and not needed for a block this small).
struct TransposeParams {
    batch: u32,
    rows: u32,
    cols: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> tp: TransposeParams;
@group(0) @binding(1) var<storage, read> tp_x: array<elem4>;
@group(0) @binding(2) var<storage, read_write> tp_y: array<elem4>;

@compute @workgroup_size(WG)
fn transpose4x4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let item = linear_index(wg, nwg, lid);
    let r4 = tp.rows / 4u;
    let c4 = tp.cols / 4u;
    if (item >= tp.batch * r4 * c4) { return; }
    let b = item / (r4 * c4);
    let t = item % (r4 * c4);
    let tr = t / c4;
    let tc = t % c4;
    let src = (b * tp.rows + 4u * tr) * c4 + tc;
    let a0 = tp_x[src];
    let a1 = tp_x[src + c4];
    let a2 = tp_x[src + 2u * c4];
    let a3 = tp_x[src + 3u * c4];
    let dst = (b * tp.cols + 4u * tc) * r4 + tr;
    tp_y[dst] = elem4(a0.x, a1.x, a2.x, a3.x);
    tp_y[dst + r4] = elem4(a0.y, a1.y, a2.y, a3.y);
    tp_y[dst + 2u * r4] = elem4(a0.z, a1.z, a2.z, a3.z);
    tp_y[dst + 3u * r4] = elem4(a0.w, a1.w, a2.w, a3.w);
}

// ---------------------------------------------------------------------------------------------
// Casts between f32 and f16 on bit patterns. Integer arithmetic only, so the result is the
// IEEE round-to-nearest-even conversion on every adapter (WGSL leaves the rounding direction and
// out-of-range results of f16() and pack2x16float to the implementation, and some flush
// subnormals). One invocation per u32 word of the f16 side, i.e. two elements.

struct CastParams {
    n: u32,     // elements
    words: u32, // u32 words of the f16 side, ceil(n / 2)
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> cs: CastParams;
@group(0) @binding(1) var<storage, read> cs_x: array<u32>;
@group(0) @binding(2) var<storage, read_write> cs_y: array<u32>;

fn f32_bits_to_f16(x: u32) -> u32 {
    let sign = (x >> 16u) & 0x8000u;
    let e = i32((x >> 23u) & 0xffu);
    let m = x & 0x7fffffu;
    if (e == 255) {
        // Inf stays inf; NaN stays a quiet NaN with the top payload bits.
        return select(sign | 0x7c00u, sign | 0x7e00u | (m >> 13u), m != 0u);
    }
    let he = e - 112; // f16 biased exponent
    if (he >= 31) {
        return sign | 0x7c00u;
    }
    if (he <= 0) {
        // f16 subnormal: value = k * 2^-24 with k = significand >> (14 - he).
        let s = u32(14 - he);
        if (s > 24u) {
            return sign; // below half the smallest subnormal
        }
        let sig = m | 0x800000u;
        let k = sig >> s;
        let rem = sig & ((1u << s) - 1u);
        let halfway = 1u << (s - 1u);
        let up = rem > halfway || (rem == halfway && (k & 1u) == 1u);
        return sign | (k + select(0u, 1u, up));
    }
    let bits = (u32(he) << 10u) | (m >> 13u);
    let rem = m & 0x1fffu;
    // A carry out of the mantissa bumps the exponent, up to inf: that is what RNE wants.
    let up = rem > 0x1000u || (rem == 0x1000u && (bits & 1u) == 1u);
    return sign | (bits + select(0u, 1u, up));
}

fn f16_bits_to_f32(h: u32) -> u32 {
    let sign = (h & 0x8000u) << 16u;
    let e = (h >> 10u) & 0x1fu;
    let m = h & 0x3ffu;
    if (e == 0u) {
        if (m == 0u) {
            return sign;
        }
        // Subnormal: normalise. The leading one of m sits at bit p; value = m * 2^-24.
        let p = firstLeadingBit(m);
        let mant = (m << (23u - p)) & 0x7fffffu;
        return sign | ((p + 103u) << 23u) | mant;
    }
    if (e == 31u) {
        return sign | 0x7f800000u | (m << 13u);
    }
    return sign | ((e + 112u) << 23u) | (m << 13u);
}

@compute @workgroup_size(WG)
fn cast_f32_f16(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let w = linear_index(wg, nwg, lid);
    if (w >= cs.words) { return; }
    let lo = f32_bits_to_f16(cs_x[2u * w]);
    // An odd count leaves the last word's high half as padding; it is written as +0.
    var hi = 0u;
    if (2u * w + 1u < cs.n) {
        hi = f32_bits_to_f16(cs_x[2u * w + 1u]);
    }
    cs_y[w] = lo | (hi << 16u);
}

@compute @workgroup_size(WG)
fn cast_f16_f32(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let w = linear_index(wg, nwg, lid);
    if (w >= cs.words) { return; }
    let v = cs_x[w];
    cs_y[2u * w] = f16_bits_to_f32(v & 0xffffu);
    if (2u * w + 1u < cs.n) {
        cs_y[2u * w + 1u] = f16_bits_to_f32(v >> 16u);
    }
}

// Same-dtype cast: a plain copy of u32 words (f16 pairs travel together).
@compute @workgroup_size(WG)
fn copy_words(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let w = linear_index(wg, nwg, lid);
    if (w >= cs.words) { return; }
    cs_y[w] = cs_x[w];
}

// ---------------------------------------------------------------------------------------------
// Embedding gather: y[t, :] = table[ids[t], :]. Ids >= vocab give a zero row (never a read out
// of bounds); the CPU reference does the same.

struct GatherParams {
    n: u32, // output elements
    d: u32,
    vocab: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> ga: GatherParams;
@group(0) @binding(1) var<storage, read> ga_ids: array<u32>;
@group(0) @binding(2) var<storage, read> ga_table: array<elem>;
@group(0) @binding(3) var<storage, read_write> ga_y: array<elem>;

@compute @workgroup_size(WG)
fn gather(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= ga.n) { return; }
    let id = ga_ids[i / ga.d];
    if (id < ga.vocab) {
        ga_y[i] = ga_table[id * ga.d + i % ga.d];
    } else {
        ga_y[i] = elem(0.0);
    }
}

// D % 4 == 0: rows move as vec4s (n and d in vec4 units).
@group(0) @binding(1) var<storage, read> ga4_ids: array<u32>;
@group(0) @binding(2) var<storage, read> ga4_table: array<elem4>;
@group(0) @binding(3) var<storage, read_write> ga4_y: array<elem4>;

@compute @workgroup_size(WG)
fn gather_vec4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= ga.n) { return; }
    let id = ga4_ids[i / ga.d];
    if (id < ga.vocab) {
        ga4_y[i] = ga4_table[id * ga.d + i % ga.d];
    } else {
        ga4_y[i] = elem4(); // zero in every storage dtype
    }
}

// ---------------------------------------------------------------------------------------------
// Mean over tokens: [B, T, D] -> [B, D], optionally weighted by a [B, T] mask. One invocation
// per (b, d) walks T; neighbouring invocations read neighbouring d, so loads stay contiguous.

struct MeanParams {
    b: u32,
    t: u32,
    d: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> mt: MeanParams;
@group(0) @binding(1) var<storage, read> mt_x: array<elem>;
@group(0) @binding(2) var<storage, read_write> mt_y: array<elem>;

@compute @workgroup_size(WG)
fn mean_tokens(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= mt.b * mt.d) { return; }
    let b = i / mt.d;
    let col = i % mt.d;
    var acc = 0.0;
    for (var t = 0u; t < mt.t; t++) {
        acc += f32(mt_x[(b * mt.t + t) * mt.d + col]);
    }
    mt_y[i] = elem(acc / f32(mt.t));
}

@group(0) @binding(1) var<storage, read> mm_x: array<elem>;
@group(0) @binding(2) var<storage, read> mm_mask: array<elem>;
@group(0) @binding(3) var<storage, read_write> mm_y: array<elem>;

// sentence-transformers mean pooling: sum(x * m) / max(sum(m), 1e-9).
@compute @workgroup_size(WG)
fn mean_tokens_masked(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= mt.b * mt.d) { return; }
    let b = i / mt.d;
    let col = i % mt.d;
    var acc = 0.0;
    var weight = 0.0;
    for (var t = 0u; t < mt.t; t++) {
        let m = f32(mm_mask[b * mt.t + t]);
        acc += f32(mm_x[(b * mt.t + t) * mt.d + col]) * m;
        weight += m;
    }
    mm_y[i] = elem(acc / max(weight, 1e-9));
}

// ---------------------------------------------------------------------------------------------
// Sinusoidal timestep embedding: y[b, j] for j < half is trig(t * f_j) with
// f_j = exp(coef * j), coef = -ln(max_period) / (half - shift) (computed on the host).
// cos_first = 1 gives [cos | sin] (ADM, diffusers flip_sin_to_cos), else [sin | cos]; an odd dim
// leaves the last column 0.

struct TimestepParams {
    b: u32,
    dim: u32,
    half: u32,
    cos_first: u32,
    coef: f32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> ts: TimestepParams;
@group(0) @binding(1) var<storage, read> ts_t: array<f32>;
@group(0) @binding(2) var<storage, read_write> ts_y: array<elem>;

// 2*pi split so that k * HI is exact for |k| < 2^16 (HI has 8 significant bits): Vulkan only
// bounds sin/cos error on [-pi, pi], and timesteps reach arguments near 1000.
const TWO_PI_HI: f32 = 6.28125;
const TWO_PI_LO: f32 = 0.0019353071795864769;

fn reduce_angle(a: f32) -> f32 {
    let k = round(a * 0.15915494309189535);
    return (a - k * TWO_PI_HI) - k * TWO_PI_LO;
}

@compute @workgroup_size(WG)
fn timestep_embedding(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= ts.b * ts.dim) { return; }
    let b = i / ts.dim;
    let j = i % ts.dim;
    if (j >= 2u * ts.half) {
        ts_y[i] = elem(0.0);
        return;
    }
    let second = j >= ts.half;
    let k = select(j, j - ts.half, second);
    let arg = reduce_angle(ts.scale * ts_t[b] * exp(ts.coef * f32(k)));
    let use_cos = second != (ts.cos_first == 1u);
    ts_y[i] = elem(select(sin(arg), cos(arg), use_cos));
}

// ---------------------------------------------------------------------------------------------
// ADM scale-shift: y = x * (1 + scale[b, c]) + shift[b, c], x seen as [B, G, C, S] (G = frames
// of a clip, 1 for images) and emb as [B, 2C] = [scale | shift].

struct ScaleShiftParams {
    n: u32,
    c: u32,
    s: u32, // spatial elements per channel
    g: u32, // frames per emb row
}

@group(0) @binding(0) var<uniform> ss: ScaleShiftParams;
@group(0) @binding(1) var<storage, read> ss_x: array<elem>;
@group(0) @binding(2) var<storage, read> ss_emb: array<elem>;
@group(0) @binding(3) var<storage, read_write> ss_y: array<elem>;

@compute @workgroup_size(WG)
fn scale_shift(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= ss.n) { return; }
    let ch = i / ss.s;
    let c = ch % ss.c;
    let b = ch / (ss.c * ss.g);
    let row = b * 2u * ss.c;
    let scale = f32(ss_emb[row + c]);
    let shift = f32(ss_emb[row + ss.c + c]);
    ss_y[i] = elem(f32(ss_x[i]) * (1.0 + scale) + shift);
}

// S % 4 == 0: four spatial neighbours (one channel) per invocation, as vec4s (n in vec4 units).
@group(0) @binding(1) var<storage, read> ss4_x: array<elem4>;
@group(0) @binding(2) var<storage, read> ss4_emb: array<elem>;
@group(0) @binding(3) var<storage, read_write> ss4_y: array<elem4>;

@compute @workgroup_size(WG)
fn scale_shift_vec4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wg, nwg, lid);
    if (i >= ss.n) { return; }
    let ch = (4u * i) / ss.s;
    let c = ch % ss.c;
    let b = ch / (ss.c * ss.g);
    let row = b * 2u * ss.c;
    let scale = f32(ss4_emb[row + c]);
    let shift = f32(ss4_emb[row + ss.c + c]);
    ss4_y[i] = elem4(vec4<f32>(ss4_x[i]) * (1.0 + scale) + shift);
}
