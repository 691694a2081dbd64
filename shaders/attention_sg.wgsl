// The `rows` attention for adapters whose subgroups are exactly 8 lanes: the same op, bindings
// and uniform as attention.wgsl (from attention_common.wgsl); a separate file because a module
// that uses subgroup builtins does not compile on devices without them.
//
// On CPU Vulkan every storage load is a loop over the SIMD lanes, and in `rows` the lanes of a
// (batch, head) all load the same key rows. Here a workgroup holds WG queries of one (batch,
// head) (layouts without a second batch axis), and its subgroups walk the keys eight at a time:
// lane l loads the k and v rows of key j0 + l, and `subgroupBroadcast` from each constant lane
// (one extract and splat) hands them to every query. That is 2 * D4 loads per eight keys instead
// of 16 * D4 (four keys of k and v per step). All lanes stay active (queries past Tq redo the
// last query and store nothing) and every loop bound is uniform, so the broadcasts stay in
// uniform control flow; WG is a multiple of 8 so no subgroup is partial.

#include "attention_common.wgsl"

// Folds logits of eight keys into the running state; returns their weights (0 where invalid)
// relative to the new running max, after rescaling the accumulator.
fn softmax_step8(s0_in: vec4<f32>, s1_in: vec4<f32>, ok0: vec4<bool>, ok1: vec4<bool>) -> mat2x4<f32> {
    let s0 = select(vec4<f32>(NEG), s0_in, ok0);
    let s1 = select(vec4<f32>(NEG), s1_in, ok1);
    let m4 = max(s0, s1);
    let m_new = max(m_run, max(max(m4.x, m4.y), max(m4.z, m4.w)));
    let corr = exp(m_run - m_new);
    let w0 = select(vec4<f32>(0.0), exp(s0 - m_new), ok0);
    let w1 = select(vec4<f32>(0.0), exp(s1 - m_new), ok1);
    let ws = w0 + w1;
    l_run = l_run * corr + (ws.x + ws.y + ws.z + ws.w);
    m_run = m_new;
    for (var i = 0u; i < D4; i++) {
        acc[i] *= corr;
    }
    return mat2x4<f32>(w0, w1);
}

// Whether this lane's prefix key `j` (clamped `jc`) is kept, as 0/1 for the broadcasts.
fn prefix_keep(row: Row, j: u32, jc: u32) -> u32 {
    var keep = j < p.plen;
    if (HAS_MASK) {
        keep = keep && f32(pmask[row.b1 * p.plen + jc]) != 0.0;
    }
    return u32(keep);
}

// Keys j0..j0+7 of one source of `len` keys; `ok*` and `extra*` are per query (bias, causal
// mask), `keep` this lane's key in or out for every query (padding mask, end of the source).
fn attend8(ksrc: u32, vsrc: u32, kl: Lay, vl: Lay, row: Row, j0: u32, len: u32, lane: u32,
           ok0_in: vec4<bool>, ok1_in: vec4<bool>, extra0: vec4<f32>, extra1: vec4<f32>, keep: u32) {
    let jc = min(j0 + lane, len - 1u);
    let kb = lay_base(kl, row.b1, row.b2, row.h, jc);
    var s0 = vec4<f32>(0.0);
    var s1 = vec4<f32>(0.0);
    for (var i = 0u; i < D4; i++) {
        let q = qv[i];
        let k = row4(ksrc, kb, kl.dim, i);
        s0 += vec4<f32>(dot(q, subgroupBroadcast(k, 0u)), dot(q, subgroupBroadcast(k, 1u)),
                        dot(q, subgroupBroadcast(k, 2u)), dot(q, subgroupBroadcast(k, 3u)));
        s1 += vec4<f32>(dot(q, subgroupBroadcast(k, 4u)), dot(q, subgroupBroadcast(k, 5u)),
                        dot(q, subgroupBroadcast(k, 6u)), dot(q, subgroupBroadcast(k, 7u)));
    }
    let kept0 = vec4<u32>(subgroupBroadcast(keep, 0u), subgroupBroadcast(keep, 1u),
                          subgroupBroadcast(keep, 2u), subgroupBroadcast(keep, 3u));
    let kept1 = vec4<u32>(subgroupBroadcast(keep, 4u), subgroupBroadcast(keep, 5u),
                          subgroupBroadcast(keep, 6u), subgroupBroadcast(keep, 7u));
    let ok0 = ok0_in & (kept0 != vec4<u32>(0u));
    let ok1 = ok1_in & (kept1 != vec4<u32>(0u));
    let w = softmax_step8(s0 * p.scale + extra0, s1 * p.scale + extra1, ok0, ok1);
    let vb = lay_base(vl, row.b1, row.b2, row.h, jc);
    for (var i = 0u; i < D4; i++) {
        let v = row4(vsrc, vb, vl.dim, i);
        acc[i] += w[0].x * subgroupBroadcast(v, 0u) + w[0].y * subgroupBroadcast(v, 1u)
                + w[0].z * subgroupBroadcast(v, 2u) + w[0].w * subgroupBroadcast(v, 3u)
                + w[1].x * subgroupBroadcast(v, 4u) + w[1].y * subgroupBroadcast(v, 5u)
                + w[1].z * subgroupBroadcast(v, 6u) + w[1].w * subgroupBroadcast(v, 7u);
    }
}

@compute @workgroup_size(WG)
fn rows_sg8(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32,
            @builtin(subgroup_invocation_id) lane: u32) {
    let lin = wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y;
    let tiles_q = (p.tq + WG - 1u) / WG;
    // Uniform per workgroup, like every branch and loop bound below.
    let g = lin / tiles_q;
    if (g >= p.n_b1 * p.heads) { return; }
    let t_first = (lin % tiles_q) * WG;
    let t_last = min(p.tq, t_first + WG) - 1u;
    let row = Row(g / p.heads, 0u, g % p.heads, min(t_first + lid, t_last));
    begin_row(row);
    let lane4 = vec4<u32>(0u, 1u, 2u, 3u);
    let yes = vec4<bool>(true);
    if (HAS_PREFIX) {
        for (var j0 = 0u; j0 < p.plen; j0 += 8u) {
            let keep = prefix_keep(row, j0 + lane, min(j0 + lane, p.plen - 1u));
            attend8(SRC_PK, SRC_PV, p.pk, p.pv, row, j0, p.plen, lane, yes, yes, vec4<f32>(0.0),
                    vec4<f32>(0.0), keep);
        }
    }
    // Keys up to the last query's causal end; each query masks its own.
    let end = self_end(t_last);
    for (var j0 = 0u; j0 < end; j0 += 8u) {
        let j = vec4<u32>(j0) + lane4;
        let j1 = j + vec4<u32>(4u);
        attend8(SRC_K, SRC_V, p.k, p.v, row, j0, p.tk, lane, self_valid(row, j), self_valid(row, j1),
                self_extra(row, j), self_extra(row, j1), 1u);
    }
    if (t_first + lid < p.tq) {
        finish_row(row);
    }
}
