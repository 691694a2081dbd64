mod common;

use ardup_gpu::graph::run_op;
use ardup_gpu::ops::norm::{GroupNorm, GroupNormMode, LayerNorm, RmsNorm};
use ardup_gpu::ops::{self, Op};
use ardup_gpu::tensor::{DType, HostTensor, Tensor, TensorDesc};
use common::{assert_close, check_op, dtypes, gpu, Rng};

// f32: the GPU merges f32 (count, mean, M2) summaries while the reference accumulates in f64;
// on O(1) data over up to ~1e5 elements that differs by a few 1e-7 relative in mean and rstd,
// and outputs (up to ~|gamma| * 2 + |beta| ~ 6) inherit it, so 2e-5 absolute + 1e-5 relative.
// f16 storage: same f32 math, then the output is rounded to f16 (relative 2^-11 ~ 4.9e-4).
fn tol(dtype: DType) -> (f32, f32) {
    match dtype {
        DType::F32 => (2e-5, 1e-5),
        DType::F16 => (2e-3, 1e-3),
        DType::U32 => unreachable!("norms are float-only"),
    }
}

/// x, then `affine` of (gamma, beta) with `channels` entries.
fn norm_inputs(rng: &mut Rng, shape: &[usize], channels: usize, affine: usize) -> Vec<HostTensor> {
    let mut v = vec![HostTensor::random(shape.to_vec(), rng.next_u64(), 2.0)];
    for _ in 0..affine {
        v.push(HostTensor::random([channels], rng.next_u64(), 1.5));
    }
    v
}

fn random_spatial(rng: &mut Rng) -> Vec<usize> {
    let rank = rng.range(0, 3);
    (0..rank)
        .map(|_| match rng.range(0, 3) {
            0 => 1,
            1 => rng.range(2, 5),
            _ => rng.range(5, 19),
        })
        .collect()
}

#[test]
fn group_norm_image_matches_cpu_on_random_shapes() {
    let mut rng = Rng::new(11);
    for dtype in dtypes() {
        for groups in [1, 4, 32] {
            for case in 0..4 {
                let cpg = rng.range(1, 3);
                let c = groups * cpg;
                let mut shape = vec![rng.range(1, 3), c];
                shape.extend(random_spatial(&mut rng));
                let affine = case % 3;
                let op = GroupNorm::new(groups, 1e-6).with_silu(case % 2 == 1);
                let (atol, rtol) = tol(dtype);
                check_op(
                    op,
                    &norm_inputs(&mut rng, &shape, c, affine),
                    dtype,
                    atol,
                    rtol,
                    &format!(
                        "groups={groups} shape={shape:?} affine={affine} silu={}",
                        op.silu
                    ),
                );
            }
        }
    }
}

/// Clip group norm, checked against the CPU clip reference and that reference against an
/// independent construction: stats over (frames, channels of a group, pixels) are image-mode
/// stats of the clip transposed to [B, C, F*H*W].
#[test]
fn group_norm_clip_spans_all_frames() {
    let mut rng = Rng::new(12);
    for dtype in dtypes() {
        for (frames, h, w) in [(1, 3, 5), (6, 4, 4), (6, 3, 3)] {
            let (b, c, groups) = (2, 8, 4);
            let shape = [b, frames, c, h, w];
            let inputs = norm_inputs(&mut rng, &shape, c, 2);
            let op = GroupNorm::new(groups, 1e-5)
                .with_silu(true)
                .with_mode(GroupNormMode::Clip { frames });
            let (atol, rtol) = tol(dtype);
            let ctx = format!("clip {shape:?}");
            check_op(op, &inputs, dtype, atol, rtol, &ctx);
            let view = inputs[0].clone().reshape([b * frames, c, h, w]).unwrap();
            let flat = [view, inputs[1].clone(), inputs[2].clone()];
            check_op(
                op,
                &flat,
                dtype,
                atol,
                rtol,
                &format!("{ctx} as [B*F, C, H, W]"),
            );
            if dtype == DType::F32 {
                check_clip_reference(op, &inputs, [b, frames, c, h * w], groups);
            }
        }
    }
}

fn check_clip_reference(op: GroupNorm, inputs: &[HostTensor], dims: [usize; 4], groups: usize) {
    let [b, f, c, s] = dims;
    let clip = |bi: usize, fi: usize, ci: usize, si: usize| ((bi * f + fi) * c + ci) * s + si;
    let moved = |bi: usize, fi: usize, ci: usize, si: usize| ((bi * c + ci) * f + fi) * s + si;
    let mut t = HostTensor::zeros([b, c, f * s]);
    for (bi, fi, ci, si) in iter4(dims) {
        t.data[moved(bi, fi, ci, si)] = inputs[0].data[clip(bi, fi, ci, si)];
    }
    let image = GroupNorm::new(groups, op.eps).with_silu(op.silu);
    let want_t = ops::run_cpu(&image, &[&t, &inputs[1], &inputs[2]]).unwrap();
    let got = ops::run_cpu(&op, &inputs.iter().collect::<Vec<_>>()).unwrap();
    let mut want = HostTensor::zeros(got[0].shape.clone());
    for (bi, fi, ci, si) in iter4(dims) {
        want.data[clip(bi, fi, ci, si)] = want_t[0].data[moved(bi, fi, ci, si)];
    }
    // Both references sum the same values in another order in f64: only f32 output rounding.
    assert_close(
        &got[0],
        &want,
        1e-6,
        1e-6,
        "clip reference vs transposed image reference",
    );
}

fn iter4(d: [usize; 4]) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    (0..d[0]).flat_map(move |a| {
        (0..d[1])
            .flat_map(move |b| (0..d[2]).flat_map(move |c| (0..d[3]).map(move |e| (a, b, c, e))))
    })
}

#[test]
fn group_norm_per_frame_is_image_on_the_frame_view() {
    let mut rng = Rng::new(13);
    let (b, f, c, h, w) = (2, 3, 12, 5, 3);
    let inputs = norm_inputs(&mut rng, &[b, f, c, h, w], c, 2);
    let per_frame = GroupNorm::new(4, 1e-5).with_mode(GroupNormMode::PerFrame);
    assert_eq!(entries(per_frame, &[b, f, c, h, w]), ["fused"]);
    for dtype in dtypes() {
        let (atol, rtol) = tol(dtype);
        check_op(per_frame, &inputs, dtype, atol, rtol, "per-frame");
    }
    let view = inputs[0].clone().reshape([b * f, c, h, w]).unwrap();
    let image = ops::run_cpu(&GroupNorm::new(4, 1e-5), &[&view, &inputs[1], &inputs[2]]).unwrap();
    let frames = ops::run_cpu(&per_frame, &inputs.iter().collect::<Vec<_>>()).unwrap();
    assert_eq!(
        frames[0].data, image[0].data,
        "per-frame == image on the view"
    );
}

/// Groups long enough to split across workgroups: forced with a small `max_chunk` (chunks that
/// straddle clip frames, scalar and vec4 kernels, a chunk count that does not divide the row),
/// and once at the adapter's default threshold.
#[test]
fn group_norm_split_path_matches_cpu() {
    let mut rng = Rng::new(14);
    let cases: Vec<(GroupNorm, Vec<usize>)> = vec![
        (chunked(GroupNorm::new(4, 1e-6), 100), vec![2, 8, 7, 9]),
        (chunked(GroupNorm::new(4, 1e-6), 64), vec![1, 8, 8, 8]),
        (
            chunked(GroupNorm::new(2, 1e-5).with_silu(true), 300)
                .with_mode(GroupNormMode::Clip { frames: 6 }),
            vec![1, 6, 4, 5, 11],
        ),
        (
            chunked(GroupNorm::new(32, 1e-5), 200).with_mode(GroupNormMode::Clip { frames: 6 }),
            vec![1, 6, 64, 8, 8],
        ),
    ];
    for (op, shape) in &cases {
        assert_eq!(
            entries(*op, shape),
            ["partial", "combine", "apply"],
            "{shape:?}"
        );
    }
    for dtype in dtypes() {
        for (op, shape) in &cases {
            let (atol, rtol) = tol(dtype);
            let inputs = norm_inputs(&mut rng, shape, shape[shape.len() - 3], 2);
            check_op(*op, &inputs, dtype, atol, rtol, &format!("split {shape:?}"));
        }
    }
    // 160 000 elements in one group: past the default single-workgroup limit on every class.
    let shape = [1, 4, 200, 200];
    assert_eq!(entries(GroupNorm::new(1, 1e-6), &shape).len(), 3);
    let inputs = norm_inputs(&mut rng, &shape, 4, 2);
    let (atol, rtol) = tol(DType::F32);
    check_op(
        GroupNorm::new(1, 1e-6),
        &inputs,
        DType::F32,
        atol,
        rtol,
        "default split",
    );
}

/// Entry points (vec4 suffix dropped) the op plans for an f32 x of `shape` with gamma and beta.
fn entries(op: GroupNorm, shape: &[usize]) -> Vec<&'static str> {
    let c = match op.mode {
        _ if shape.len() == 5 => shape[2],
        _ => shape[1],
    };
    let ins = [
        TensorDesc::f32(shape.to_vec()),
        TensorDesc::f32([c]),
        TensorDesc::f32([c]),
    ];
    let outs = op.infer(&ins).unwrap();
    let plan = op.plan(gpu(), &ins, &outs).unwrap();
    plan.dispatches
        .iter()
        .map(|d| d.entry.trim_end_matches('4'))
        .collect()
}

fn chunked(mut op: GroupNorm, max_chunk: usize) -> GroupNorm {
    op.max_chunk = Some(max_chunk);
    op
}

/// Mean 1e3 and unit spread: E[x^2] - E[x]^2 in f32 loses the variance to cancellation (x^2 is
/// 1e6 with ulp 0.06), so only a centred algorithm passes. The reference is f64 end to end.
#[test]
fn group_norm_large_offset_uses_centred_statistics() {
    let (n, c, s, groups) = (2, 8, 1111, 2);
    let mut x = HostTensor::random([n, c, s], 99, 1.7);
    x.data.iter_mut().for_each(|v| *v += 1000.0);
    let len = c / groups * s;
    let want = HostTensor {
        shape: x.shape.clone(),
        data: x
            .data
            .chunks(len)
            .flat_map(|g| normalise_f64(g, 1e-6))
            .collect(),
    };
    // The f32 mean itself is only known to ~ulp(1000) = 6e-5, i.e. 6e-5 / std (~1) in the
    // output; the Chan merges add a few such roundings, hence 1e-3. A naive E[x^2] - E[x]^2
    // misses by more than that (asserted below), so this test can tell them apart.
    let (atol, rtol) = (1e-3, 1e-3);
    assert!(naive_f32_rstd_error(&x.data[..len]) > 10.0 * atol);
    for max_chunk in [None, Some(500)] {
        let mut op = GroupNorm::new(groups, 1e-6);
        op.max_chunk = max_chunk;
        let g = gpu();
        let t = Tensor::upload(g, &x, DType::F32).unwrap();
        let got = run_op(g, op, &[&t]).unwrap()[0].download(g).unwrap();
        assert_close(
            &got,
            &want,
            atol,
            rtol,
            &format!("offset 1e3, max_chunk {max_chunk:?}"),
        );
    }
}

fn normalise_f64(g: &[f32], eps: f64) -> Vec<f32> {
    let n = g.len() as f64;
    let mean = g.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = g.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let rstd = 1.0 / (var + eps).sqrt();
    g.iter()
        .map(|&v| ((v as f64 - mean) * rstd) as f32)
        .collect()
}

/// Relative error of rstd from the one-pass f32 formula on this group.
fn naive_f32_rstd_error(g: &[f32]) -> f32 {
    let n = g.len() as f32;
    let (s, s2) = g
        .iter()
        .fold((0.0f32, 0.0f32), |(a, b), &v| (a + v, b + v * v));
    let var32 = (s2 / n - (s / n) * (s / n)).max(0.0);
    let exact = normalise_f64(g, 0.0);
    let std64 =
        (g[0] as f64 - g.iter().map(|&v| v as f64).sum::<f64>() / n as f64) / exact[0] as f64;
    ((var32.sqrt() as f64 - std64.abs()).abs() / std64.abs()) as f32
}

#[test]
fn group_norm_rejects_bad_shapes() {
    let bad: Vec<(GroupNorm, Vec<Vec<usize>>, &str)> = vec![
        (GroupNorm::new(32, 1e-5), vec![vec![1, 48, 4, 4]], "C = 48"),
        (GroupNorm::new(0, 1e-5), vec![vec![1, 4, 4]], "groups = 0"),
        (GroupNorm::new(4, 1e-5), vec![vec![8]], "[N, C, *spatial]"),
        (
            GroupNorm::new(4, 1e-5),
            vec![vec![1, 8, 3], vec![4]],
            "gamma must be [8]",
        ),
        (
            GroupNorm::new(4, 1e-5),
            vec![vec![1, 8], vec![8], vec![8, 1]],
            "beta must be [8]",
        ),
        (
            GroupNorm::new(4, 1e-5).with_mode(GroupNormMode::Clip { frames: 6 }),
            vec![vec![1, 5, 8, 2, 2]],
            "[B, 6, C, H, W]",
        ),
        (
            GroupNorm::new(4, 1e-5).with_mode(GroupNormMode::Clip { frames: 6 }),
            vec![vec![4, 8, 2, 2]],
            "[B*6, C, *spatial]",
        ),
        (
            GroupNorm::new(4, 1e-5).with_mode(GroupNormMode::PerFrame),
            vec![vec![6, 8, 2, 2]],
            "[B, F, C, H, W]",
        ),
    ];
    for (op, shapes, needle) in bad {
        expect_error(op, &shapes, needle);
    }
}

/// Runs `op` on zero tensors of `shapes` and asserts it fails with a message naming `needle`.
fn expect_error(op: impl Op + 'static, shapes: &[Vec<usize>], needle: &str) {
    let g = gpu();
    let name = op.name();
    let tensors: Vec<Tensor> = shapes
        .iter()
        .map(|s| Tensor::upload(g, &HostTensor::zeros(s.clone()), DType::F32).unwrap())
        .collect();
    let refs: Vec<&Tensor> = tensors.iter().collect();
    let err = run_op(g, op, &refs).expect_err(needle).to_string();
    assert!(
        err.contains(name) && err.contains(needle),
        "{shapes:?}: {err}"
    );
}

#[test]
fn layer_norm_matches_cpu() {
    let mut rng = Rng::new(15);
    for dtype in dtypes() {
        for d in [1, 7, 384, 4099] {
            for affine in 0..=2 {
                let rows = [rng.range(1, 5), rng.range(1, 3)];
                let shape = [rows[0], rows[1], d];
                let eps = if affine == 2 { 1e-12 } else { 1e-5 };
                let (atol, rtol) = tol(dtype);
                check_op(
                    LayerNorm::new(eps),
                    &norm_inputs(&mut rng, &shape, d, affine),
                    dtype,
                    atol,
                    rtol,
                    &format!("layer norm {shape:?} affine={affine}"),
                );
            }
        }
    }
}

/// Rows split across workgroups, and more rows than one grid dimension holds (65535), which
/// the kernels must recover from a folded grid.
#[test]
fn layer_norm_split_rows_and_folded_grid() {
    let mut rng = Rng::new(16);
    let (atol, rtol) = tol(DType::F32);
    let mut op = LayerNorm::new(1e-5);
    op.max_chunk = Some(512);
    for d in [2053, 4096] {
        let inputs = norm_inputs(&mut rng, &[3, d], d, 2);
        check_op(op, &inputs, DType::F32, atol, rtol, &format!("split D={d}"));
    }
    let inputs = norm_inputs(&mut rng, &[70_001, 3], 3, 2);
    check_op(
        LayerNorm::new(1e-5),
        &inputs,
        DType::F32,
        atol,
        rtol,
        "70001 rows",
    );
}

#[test]
fn rms_norm_matches_cpu() {
    let mut rng = Rng::new(17);
    for dtype in dtypes() {
        for d in [1, 7, 384, 4096] {
            let shape = [rng.range(1, 6), d];
            let (atol, rtol) = tol(dtype);
            check_op(
                RmsNorm::new(1e-6),
                &norm_inputs(&mut rng, &shape, d, 1),
                dtype,
                atol,
                rtol,
                &format!("rms norm {shape:?}"),
            );
        }
        let mut split = RmsNorm::new(1e-6);
        split.max_chunk = Some(256);
        let (atol, rtol) = tol(dtype);
        let inputs = norm_inputs(&mut rng, &[2, 1031], 1031, 1);
        check_op(split, &inputs, dtype, atol, rtol, "rms split");
    }
}

/// |x| up to 300 squares past f16's largest value (65504): only f32 accumulation survives.
#[test]
fn rms_norm_f16_accumulates_in_f32() {
    if !dtypes().contains(&DType::F16) {
        return;
    }
    let mut x = HostTensor::random([4, 512], 5, 300.0);
    x.data[0] = 300.0;
    let w = HostTensor::random([512], 6, 1.0);
    let (atol, rtol) = tol(DType::F16);
    check_op(
        RmsNorm::new(1e-6),
        &[x, w],
        DType::F16,
        atol,
        rtol,
        "rms f16 large",
    );
}

#[test]
fn layer_and_rms_norm_reject_bad_shapes() {
    expect_error(
        LayerNorm::new(1e-5),
        &[vec![4, 8], vec![7]],
        "gamma must be [8]",
    );
    expect_error(
        LayerNorm::new(1e-5),
        &[vec![4, 8], vec![8], vec![4]],
        "beta must be [8]",
    );
    expect_error(LayerNorm::new(1e-5), &[vec![]], "found a scalar");
    expect_error(RmsNorm::new(1e-6), &[vec![4, 8]], "expects 2 inputs");
    expect_error(
        RmsNorm::new(1e-6),
        &[vec![4, 8], vec![4]],
        "gamma must be [8]",
    );
}
