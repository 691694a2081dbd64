// Fused attention with online softmax: one pass over the keys keeps a running max `m`, running
// sum `l` and an f32 accumulator per query row, so the [Tq, Tk] score matrix never exists.
//
// Every tensor is a strided view (element offset + strides for batch1, batch2, head, token, dim)
// so transformer, ADM channel-first qkv and temporal clip layouts need no copies. Storage is read
// through `elem4` arrays: contiguous, 4-aligned head rows load as one vector (VEC), anything else
// picks the scalar out of its vector. Keys are visited as [prefix keys ; self keys], four at a
// time, so the accumulator is rescaled once per four keys rather than once per key.

#include "attention_common.wgsl"

// Keys per shared tile in `tiled` (a multiple of 4, BK * D4 <= TILE4).
override BK: u32 = 32u;

const TILE4: u32 = 512u; // 2 tiles x 512 x vec4<f32> = 16 KiB of workgroup memory

var<workgroup> tile_k: array<vec4<f32>, TILE4>;
var<workgroup> tile_v: array<vec4<f32>, TILE4>;

// Rows are numbered (b1, head, token, b2) with b2 fastest: in the temporal layout b2 is the
// pixel, so neighbouring invocations read neighbouring addresses.
fn row_of(r: u32) -> Row {
    let b2 = r % p.n_b2;
    let rest = r / p.n_b2;
    let t = rest % p.tq;
    let rest2 = rest / p.tq;
    return Row(rest2 / p.heads, b2, rest2 % p.heads, t);
}

// ---- rows: one query row per invocation, K/V straight from storage (lavapipe) ----

// Keys j (clamped to key 0 when invalid, so every load stays inside the tensor).
fn attend_global(ksrc: u32, vsrc: u32, kl: Lay, vl: Lay, row: Row, j: vec4<u32>, valid: vec4<bool>,
                 extra: vec4<f32>) {
    let jj = select(vec4<u32>(0u), j, valid);
    let kb = vec4<u32>(lay_base(kl, row.b1, row.b2, row.h, jj.x), lay_base(kl, row.b1, row.b2, row.h, jj.y),
                       lay_base(kl, row.b1, row.b2, row.h, jj.z), lay_base(kl, row.b1, row.b2, row.h, jj.w));
    var s = vec4<f32>(0.0);
    for (var i = 0u; i < D4; i++) {
        let qi = qv[i];
        s += vec4<f32>(dot(qi, row4(ksrc, kb.x, kl.dim, i)), dot(qi, row4(ksrc, kb.y, kl.dim, i)),
                       dot(qi, row4(ksrc, kb.z, kl.dim, i)), dot(qi, row4(ksrc, kb.w, kl.dim, i)));
    }
    let w = softmax_step(s * p.scale + extra, valid);
    let vb = vec4<u32>(lay_base(vl, row.b1, row.b2, row.h, jj.x), lay_base(vl, row.b1, row.b2, row.h, jj.y),
                       lay_base(vl, row.b1, row.b2, row.h, jj.z), lay_base(vl, row.b1, row.b2, row.h, jj.w));
    for (var i = 0u; i < D4; i++) {
        acc[i] += w.x * row4(vsrc, vb.x, vl.dim, i) + w.y * row4(vsrc, vb.y, vl.dim, i)
                + w.z * row4(vsrc, vb.z, vl.dim, i) + w.w * row4(vsrc, vb.w, vl.dim, i);
    }
}

@compute @workgroup_size(WG)
fn rows(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let r = (wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y) * WG + lid;
    if (r >= p.rows) { return; }
    let row = row_of(r);
    begin_row(row);
    let lane = vec4<u32>(0u, 1u, 2u, 3u);
    if (HAS_PREFIX) {
        for (var j0 = 0u; j0 < p.plen; j0 += 4u) {
            let j = vec4<u32>(j0) + lane;
            attend_global(SRC_PK, SRC_PV, p.pk, p.pv, row, j, prefix_valid(row, j), vec4<f32>(0.0));
        }
    }
    let end = self_end(row.t);
    for (var j0 = 0u; j0 < end; j0 += 4u) {
        let j = vec4<u32>(j0) + lane;
        attend_global(SRC_K, SRC_V, p.k, p.v, row, j, self_valid(row, j), self_extra(row, j));
    }
    finish_row(row);
}

// ---- tiled: WG query rows of one (batch, head) share K/V tiles in workgroup memory (GPUs) ----

// Stages keys j0..j0+n of one source into the tiles; every invocation takes part.
fn stage_tile(ksrc: u32, vsrc: u32, kl: Lay, vl: Lay, row: Row, j0: u32, n: u32, lid: u32) {
    for (var e = lid; e < n * D4; e += WG) {
        let jl = e / D4;
        let i = e % D4;
        tile_k[e] = row4(ksrc, lay_base(kl, row.b1, row.b2, row.h, j0 + jl), kl.dim, i);
        tile_v[e] = row4(vsrc, lay_base(vl, row.b1, row.b2, row.h, j0 + jl), vl.dim, i);
    }
}

// Keys jl..jl+3 of the staged tile (indices past the staged count are masked by `valid` and
// clamped to the tile's first key).
fn attend_tile(jl: vec4<u32>, valid: vec4<bool>, extra: vec4<f32>) {
    let t = select(vec4<u32>(0u), jl, valid) * D4;
    var s = vec4<f32>(0.0);
    for (var i = 0u; i < D4; i++) {
        let qi = qv[i];
        s += vec4<f32>(dot(qi, tile_k[t.x + i]), dot(qi, tile_k[t.y + i]),
                       dot(qi, tile_k[t.z + i]), dot(qi, tile_k[t.w + i]));
    }
    let w = softmax_step(s * p.scale + extra, valid);
    for (var i = 0u; i < D4; i++) {
        acc[i] += w.x * tile_v[t.x + i] + w.y * tile_v[t.y + i] + w.z * tile_v[t.z + i]
                + w.w * tile_v[t.w + i];
    }
}

@compute @workgroup_size(WG)
fn tiled(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let lin = wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
    let tiles_q = (p.tq + WG - 1u) / WG;
    let groups = p.n_b1 * p.n_b2 * p.heads;
    // Uniform per workgroup, so the barriers below stay in uniform control flow.
    let g = lin / tiles_q;
    if (g >= groups) { return; }
    let t_first = (lin % tiles_q) * WG;
    let t_last = min(p.tq, t_first + WG) - 1u;
    var row = Row(g / (p.n_b2 * p.heads), (g / p.heads) % p.n_b2, g % p.heads, min(t_first + lid, t_last));
    let live = t_first + lid < p.tq;
    begin_row(row);
    let lane = vec4<u32>(0u, 1u, 2u, 3u);
    if (HAS_PREFIX) {
        for (var j0 = 0u; j0 < p.plen; j0 += BK) {
            let n = min(BK, p.plen - j0);
            workgroupBarrier();
            stage_tile(SRC_PK, SRC_PV, p.pk, p.pv, row, j0, n, lid);
            workgroupBarrier();
            for (var jl = 0u; jl < n; jl += 4u) {
                let l = vec4<u32>(jl) + lane;
                let valid = (l < vec4<u32>(n)) & prefix_valid(row, vec4<u32>(j0) + l);
                attend_tile(l, valid, vec4<f32>(0.0));
            }
        }
    }
    // Tiles up to the last row's causal end; each row masks its own keys.
    let end = self_end(t_last);
    for (var j0 = 0u; j0 < end; j0 += BK) {
        let n = min(BK, end - j0);
        workgroupBarrier();
        stage_tile(SRC_K, SRC_V, p.k, p.v, row, j0, n, lid);
        workgroupBarrier();
        let mine = min(n, self_end(row.t) - min(self_end(row.t), j0));
        for (var jl = 0u; jl < mine; jl += 4u) {
            let l = vec4<u32>(jl) + lane;
            let j = vec4<u32>(j0) + l;
            let valid = (l < vec4<u32>(n)) & self_valid(row, j);
            attend_tile(l, valid, self_extra(row, j));
        }
    }
    if (live) {
        finish_row(row);
    }
}
