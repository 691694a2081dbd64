mod common;

use ardup_gpu::graph::run_op;
use ardup_gpu::ops::elementwise::{Binary, BinaryKind};
use ardup_gpu::ops::tensor::{
    Cast, Concat, EmbeddingGather, MeanTokens, Permute, ScaleShift, Slice, TimestepEmbedding,
    Upsample2x,
};
use ardup_gpu::ops::Op;
use ardup_gpu::tensor::{DType, HostTensor, Tensor, TensorDesc};
use common::{assert_close, check_op, dtypes, gpu, Rng};

/// Data movement copies elements without arithmetic, so GPU and CPU must agree bit for bit.
fn check_exact(op: impl Op + Clone + 'static, inputs: &[HostTensor], dtype: DType, ctx: &str) {
    check_op(op, inputs, dtype, 0.0, 0.0, ctx);
}

fn random_shape(rng: &mut Rng, rank: usize, max: usize) -> Vec<usize> {
    (0..rank).map(|_| rng.range(1, max)).collect()
}

/// Like `check_op`, but each input is uploaded in its own dtype (ids are u32, tables float).
fn check_mixed(
    op: impl Op + Clone + 'static,
    inputs: &[(HostTensor, DType)],
    atol: f32,
    rtol: f32,
    ctx: &str,
) {
    let g = gpu();
    let tensors: Vec<Tensor> = inputs
        .iter()
        .map(|(h, d)| Tensor::upload(g, h, *d).expect("upload"))
        .collect();
    let refs: Vec<&Tensor> = tensors.iter().collect();
    let got = run_op(g, op.clone(), &refs).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    let rounded: Vec<HostTensor> = inputs.iter().map(|(h, d)| h.rounded(*d)).collect();
    let host: Vec<&HostTensor> = rounded.iter().collect();
    // Not `ops::run_cpu`: it infers with every input as f32, which the ids check rejects.
    let descs: Vec<TensorDesc> = tensors.iter().map(|t| t.desc.clone()).collect();
    op.infer(&descs).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    let want = op.cpu(&host).unwrap_or_else(|e| panic!("{ctx}: cpu: {e}"));
    assert_eq!(got.len(), want.len(), "{ctx}: output count");
    for (o, w) in got.iter().zip(&want) {
        assert_close(&o.download(g).expect("download"), w, atol, rtol, ctx);
    }
}

#[test]
fn upsample2x_is_exact() {
    let mut rng = Rng::new(10);
    let mut shapes: Vec<Vec<usize>> = vec![
        vec![1, 1, 1, 1],
        vec![2, 3, 5, 7],
        vec![1, 4, 9, 1],
        vec![1, 1, 1, 13],
        vec![3, 5],
        vec![2, 3, 2, 3, 5],
        vec![2, 3, 4, 8], // W % 4 == 0: the vec4 kernel
        vec![1, 1, 3, 4],
        vec![2, 2, 4, 12], // vec4 kernel, W not a power of two
    ];
    shapes.push(random_shape(&mut rng, 4, 12));
    for dtype in dtypes() {
        for s in &shapes {
            let x = HostTensor::random(s.clone(), rng.next_u64(), 3.0);
            check_exact(Upsample2x, &[x], dtype, &format!("upsample {s:?}"));
        }
    }
}

#[test]
fn concat_is_exact_on_every_axis_and_rank() {
    let mut rng = Rng::new(11);
    let mut cases: Vec<(Vec<usize>, usize, usize)> = vec![
        (vec![5], 0, 3),
        (vec![1], 0, 1),
        (vec![2, 3, 5, 7], 1, 4),
        (vec![6, 1, 3, 3], 0, 1),
        (vec![2, 3, 1, 5], 3, 2),
        (vec![2, 1, 3, 1, 2, 1, 3, 2], 4, 3),
        (vec![2, 1, 3, 1, 2, 1, 3, 2], 7, 1),
        (vec![2, 4, 3, 4], 1, 8), // rows split on vec4s: the vec4 kernel
        (vec![8], 0, 4),
    ];
    let s = random_shape(&mut rng, 3, 9);
    cases.push((s, 2, rng.range(1, 9)));
    for dtype in dtypes() {
        for (a_shape, axis, b_dim) in &cases {
            let mut b_shape = a_shape.clone();
            b_shape[*axis] = *b_dim;
            let a = HostTensor::random(a_shape.clone(), rng.next_u64(), 2.0);
            let b = HostTensor::random(b_shape.clone(), rng.next_u64(), 2.0);
            let ctx = format!("concat {a_shape:?} + {b_shape:?} axis {axis}");
            check_exact(Concat { axis: *axis }, &[a, b], dtype, &ctx);
        }
    }
}

#[test]
fn slice_is_exact_on_every_axis_and_rank() {
    let cases: &[(&[usize], usize, usize, usize)] = &[
        (&[9], 0, 2, 7),
        (&[1], 0, 0, 1),
        (&[4, 5, 6], 1, 4, 5),
        (&[4, 5, 6], 2, 0, 6),
        (&[3, 8, 5, 7], 1, 3, 8),
        (&[2, 1, 3, 1, 5, 1, 3, 2], 4, 1, 4),
        (&[2, 1, 3, 1, 5, 1, 3, 2], 0, 1, 2),
        (&[2, 8, 4], 1, 2, 6), // vec4-aligned rows and start: the vec4 kernel
        (&[3, 12], 1, 4, 12),
    ];
    let mut rng = Rng::new(12);
    for dtype in dtypes() {
        for &(shape, axis, start, end) in cases {
            let x = HostTensor::random(shape.to_vec(), rng.next_u64(), 2.0);
            let ctx = format!("slice {shape:?} axis {axis} {start}..{end}");
            check_exact(Slice { axis, start, end }, &[x], dtype, &ctx);
        }
    }
}

#[test]
fn data_movement_moves_u32_ids_exactly() {
    // Ids are integers below 2^24 (exact in the f32 host mirror); odd sizes and the vec4 paths.
    let ids = |shape: &[usize], seed: u64| {
        let mut rng = Rng::new(seed);
        HostTensor::from_fn(shape.to_vec(), |_| (rng.next_u64() % (1 << 24)) as f32)
    };
    let u = DType::U32;
    let (a, b) = (ids(&[3, 5], 1), ids(&[3, 2], 2));
    check_exact(Concat { axis: 1 }, &[a, b], u, "concat u32");
    let (a, b) = (ids(&[2, 4], 3), ids(&[2, 8], 4));
    check_exact(Concat { axis: 1 }, &[a, b], u, "concat_vec4 u32");
    let x = ids(&[4, 7], 5);
    check_exact(
        Slice {
            axis: 1,
            start: 2,
            end: 5,
        },
        &[x],
        u,
        "slice u32",
    );
    let x = ids(&[3, 5, 2], 6);
    check_exact(
        Permute {
            perm: vec![2, 0, 1],
        },
        &[x],
        u,
        "permute u32",
    );
    let x = ids(&[2, 8, 12], 7);
    check_exact(
        Permute {
            perm: vec![0, 2, 1],
        },
        &[x],
        u,
        "transpose4x4 u32",
    );
    check_exact(Upsample2x, &[ids(&[2, 3, 5], 8)], u, "upsample u32");
}

/// A deterministic shuffle of 0..rank.
fn random_perm(rng: &mut Rng, rank: usize) -> Vec<usize> {
    let mut p: Vec<usize> = (0..rank).collect();
    for i in (1..rank).rev() {
        p.swap(i, rng.range(0, i));
    }
    p
}

#[test]
fn permute_is_exact_for_ranks_1_to_8() {
    let mut rng = Rng::new(13);
    let mut cases: Vec<(Vec<usize>, Vec<usize>)> = vec![
        (vec![7], vec![0]),
        (vec![3, 5], vec![1, 0]),
        (vec![2, 5, 3, 7], vec![0, 2, 3, 1]),
        (vec![2, 1, 3, 1], vec![3, 2, 1, 0]),
        (vec![4, 3, 2], vec![0, 1, 2]),
        (vec![2, 3, 1, 2, 3, 1, 2, 3], vec![7, 0, 5, 2, 6, 1, 4, 3]),
        // Batched transposes with sides % 4 == 0: the 4x4 block kernel.
        (vec![2, 8, 4, 4], vec![0, 2, 3, 1]),
        (vec![8, 12], vec![1, 0]),
        (vec![4, 8, 12], vec![2, 0, 1]),
        (vec![3, 1, 4, 2, 2], vec![0, 3, 4, 1, 2]),
    ];
    for rank in [3, 5, 8] {
        let s = random_shape(&mut rng, rank, if rank == 8 { 3 } else { 6 });
        cases.push((s, random_perm(&mut rng, rank)));
    }
    for dtype in dtypes() {
        for (shape, perm) in &cases {
            let x = HostTensor::random(shape.clone(), rng.next_u64(), 2.0);
            let ctx = format!("permute {shape:?} by {perm:?}");
            check_exact(Permute { perm: perm.clone() }, &[x], dtype, &ctx);
        }
    }
}

/// The entry point the op plans for these inputs (so the tests above know they hit each path).
fn planned_entry(op: &dyn Op, inputs: &[TensorDesc]) -> &'static str {
    let outputs = op.infer(inputs).unwrap();
    op.plan(gpu(), inputs, &outputs).unwrap().dispatches[0].entry
}

#[test]
fn vector_paths_are_planned_where_shapes_allow() {
    let f = |s: &[usize]| TensorDesc::f32(s.to_vec());
    assert_eq!(
        planned_entry(&Upsample2x, &[f(&[2, 3, 4, 8])]),
        "upsample2x_vec4"
    );
    assert_eq!(
        planned_entry(&Upsample2x, &[f(&[2, 3, 5, 7])]),
        "upsample2x"
    );
    let cat = Concat { axis: 1 };
    assert_eq!(
        planned_entry(&cat, &[f(&[2, 4, 3, 4]), f(&[2, 8, 3, 4])]),
        "concat_vec4"
    );
    assert_eq!(
        planned_entry(&cat, &[f(&[2, 3, 5, 7]), f(&[2, 4, 5, 7])]),
        "concat"
    );
    let nhwc = Permute {
        perm: vec![0, 2, 3, 1],
    };
    assert_eq!(planned_entry(&nhwc, &[f(&[2, 8, 4, 4])]), "transpose4x4");
    assert_eq!(planned_entry(&nhwc, &[f(&[2, 5, 3, 7])]), "permute");
    let t = Permute {
        perm: vec![2, 0, 1],
    };
    assert_eq!(planned_entry(&t, &[f(&[4, 8, 12])]), "transpose4x4");
    let sl = Slice {
        axis: 1,
        start: 2,
        end: 6,
    };
    assert_eq!(planned_entry(&sl, &[f(&[2, 8, 4])]), "slice_vec4");
    assert_eq!(planned_entry(&sl, &[f(&[2, 8, 3])]), "slice");
    let ids = TensorDesc::new([3, 4], DType::U32);
    let gather = |d: usize| planned_entry(&EmbeddingGather, &[ids.clone(), f(&[50, d])]);
    assert_eq!(gather(64), "gather_vec4");
    assert_eq!(gather(7), "gather");
    let ss = ScaleShift { clip: true };
    let entry = planned_entry(&ss, &[f(&[2, 3, 4, 2, 4]), f(&[2, 8])]);
    assert_eq!(entry, "scale_shift_vec4");
    let entry = planned_entry(&ss, &[f(&[2, 3, 4, 5, 3]), f(&[2, 8])]);
    assert_eq!(entry, "scale_shift");
}

#[test]
fn permute_folds_grids_past_65535_workgroups() {
    // 4.2M outputs: more than 65535 workgroups at 64 invocations (lavapipe), so the grid is
    // folded into y and the kernel must recover the linear workgroup index.
    let x = HostTensor::random([2, 33, 256, 250], 14, 2.0);
    check_exact(
        Permute {
            perm: vec![0, 2, 3, 1],
        },
        &[x],
        DType::F32,
        "permute NCHW->NHWC, folded grid",
    );
}

#[test]
fn concat_folds_more_than_65535_rows() {
    // 70000 rows of vec4-aligned halves: the row grid folds rows into y and z.
    let a = HostTensor::random([70000, 4], 22, 2.0);
    let b = HostTensor::random([70000, 8], 23, 2.0);
    check_exact(Concat { axis: 1 }, &[a, b], DType::F32, "concat 70000 rows");
}

#[test]
fn cast_round_trips_match_the_cpu_on_odd_counts() {
    // Both directions need no SHADER_F16 (bit patterns through u32), so they run on every
    // adapter. The conversion is IEEE round-to-nearest-even on both sides, hence tolerance 0.
    let mut rng = Rng::new(15);
    for n in [1, 2, 3, 1001, rng.range(2, 5000)] {
        let x = HostTensor::random([n], rng.next_u64(), 70000.0);
        check_exact(
            Cast { to: DType::F16 },
            std::slice::from_ref(&x),
            DType::F32,
            "f32->f16",
        );
        let small = HostTensor::random([n], rng.next_u64(), 100.0);
        let g = gpu();
        let t = Tensor::upload(g, &small, DType::F16).unwrap();
        let got = run_op(g, Cast { to: DType::F32 }, &[&t]).unwrap()[0]
            .download(g)
            .unwrap();
        assert_close(&got, &small.rounded(DType::F16), 0.0, 0.0, "f16->f32");
        check_exact(Cast { to: DType::F32 }, &[x], DType::F32, "f32->f32 copy");
        let h = HostTensor::random([n], rng.next_u64(), 100.0);
        check_exact(Cast { to: DType::F16 }, &[h], DType::F16, "f16->f16 copy");
    }
}

fn same_bits(got: f32, want: f32) -> bool {
    (got.is_nan() && want.is_nan()) || got.to_bits() == want.to_bits()
}

#[test]
fn cast_rounds_specials_like_ieee() {
    let min_sub = 2f32.powi(-24);
    let values = vec![
        0.0,
        -0.0,
        1.0 + 2f32.powi(-11),       // tie: rounds down to the even 1.0
        1.0 + 3.0 * 2f32.powi(-11), // tie: rounds up to the even neighbour
        65504.0,
        65519.0, // rounds to 65504
        65520.0, // rounds to inf
        -1e6,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        min_sub,
        0.5 * min_sub,  // tie with 0: rounds to +0
        0.75 * min_sub, // rounds up to the smallest subnormal
        -3.3 * min_sub,
        1000.5 * min_sub,       // subnormal tie
        2f32.powi(-14) * 0.999, // just below the smallest normal
        1e-30,                  // f32 normal, far below f16: +0
        1e-40,                  // f32 subnormal: +0
    ];
    let n = values.len();
    let x = HostTensor::new([n], values.clone()).unwrap();
    let g = gpu();
    let t = Tensor::upload(g, &x, DType::F32).unwrap();
    let half_t = run_op(g, Cast { to: DType::F16 }, &[&t]).unwrap().remove(0);
    let got = half_t.download(g).unwrap();
    for (i, &v) in values.iter().enumerate() {
        let want = half::f16::from_f32(v).to_f32();
        assert!(
            same_bits(got.data[i], want),
            "f32->f16 of {v:e}: got {:e}, want {want:e}",
            got.data[i]
        );
    }
    // And back: every f16 (subnormals, inf, NaN, -0 included) widens exactly.
    let back = run_op(g, Cast { to: DType::F32 }, &[&half_t]).unwrap()[0]
        .download(g)
        .unwrap();
    for (i, (&b, &h)) in back.data.iter().zip(&got.data).enumerate() {
        assert!(
            same_bits(b, h),
            "f16->f32 of element {i}: got {b:e}, want {h:e}"
        );
    }
}

#[test]
fn cast_widens_every_f16_bit_pattern() {
    let all: Vec<f32> = (0..=u16::MAX)
        .map(|b| half::f16::from_bits(b).to_f32())
        .collect();
    let x = HostTensor::new([all.len()], all.clone()).unwrap();
    let g = gpu();
    let t = Tensor::upload(g, &x, DType::F16).unwrap();
    let got = run_op(g, Cast { to: DType::F32 }, &[&t]).unwrap()[0]
        .download(g)
        .unwrap();
    for (i, (&a, &b)) in got.data.iter().zip(&all).enumerate() {
        assert!(same_bits(a, b), "f16 bits {i:#06x}: got {a:e}, want {b:e}");
    }
}

#[test]
fn embedding_gather_is_exact_and_zeroes_out_of_range_ids() {
    let mut rng = Rng::new(16);
    let g = gpu();
    for dtype in dtypes() {
        for (ids_shape, v, d) in [
            (vec![2, 5], 11, 7),
            (vec![1, 1], 1, 1),
            (vec![9], 4, 3),
            (vec![3, 4], 50, 64),
        ] {
            let n: usize = ids_shape.iter().product();
            // Every third id is past the vocabulary, one far past it.
            let ids = HostTensor::from_fn(ids_shape.clone(), |i| match i % 3 {
                2 if i == 2 => 16_000_000.0,
                2 => (v + i) as f32,
                _ => (rng.next_u64() % v as u64) as f32,
            });
            let table = HostTensor::random([v, d], rng.next_u64(), 2.0);
            let ctx = format!("gather {ids_shape:?} from [{v}, {d}] {}", dtype.name());
            check_mixed(
                EmbeddingGather,
                &[(ids.clone(), DType::U32), (table.clone(), dtype)],
                0.0,
                0.0,
                &ctx,
            );
            if n >= 3 {
                let t = [
                    Tensor::upload(g, &ids, DType::U32).unwrap(),
                    Tensor::upload(g, &table, dtype).unwrap(),
                ];
                let out = run_op(g, EmbeddingGather, &[&t[0], &t[1]]).unwrap()[0]
                    .download(g)
                    .unwrap();
                assert!(out.data[2 * d..3 * d].iter().all(|&x| x == 0.0), "{ctx}");
            }
        }
    }
}

// Token sums run in the same order on both sides; the GPU may fuse multiply-adds and its
// division may be off by 2.5 ulp (WGSL), so f32 gets a few ulp of the O(1) sums.
// f16 storage adds the output rounding (relative 2^-11).
fn mean_tol(dtype: DType) -> (f32, f32) {
    match dtype {
        DType::F16 => (1e-3, 1e-3),
        _ => (2e-6, 2e-6),
    }
}

#[test]
fn mean_tokens_with_and_without_mask() {
    let mut rng = Rng::new(17);
    for dtype in dtypes() {
        let (atol, rtol) = mean_tol(dtype);
        for shape in [[2, 5, 7], [1, 1, 1], [3, 1, 4], [2, 77, 33]] {
            let x = HostTensor::random(shape, rng.next_u64(), 2.0);
            let ctx = format!("mean {shape:?}");
            check_op(
                MeanTokens,
                std::slice::from_ref(&x),
                dtype,
                atol,
                rtol,
                &ctx,
            );
            // Mask with a fully masked row (b = 0 when t is small): 0 / max(0, 1e-9) = 0.
            let t = shape[1];
            let mask = HostTensor::from_fn([shape[0], t], |i| {
                let (b, ti) = (i / t, i % t);
                if b == 0 && t <= 5 {
                    0.0
                } else {
                    ((ti * 7 + b) % 3 != 0) as u32 as f32
                }
            });
            let ctx = format!("masked mean {shape:?}");
            check_op(MeanTokens, &[x.clone(), mask], dtype, atol, rtol, &ctx);
            // Soft weights summing below 1 show the denominator is sum(m), not max(sum(m), 1).
            let soft = HostTensor::from_fn([shape[0], t], |i| 0.125 * ((i % 3) as f32) / t as f32);
            check_op(MeanTokens, &[x, soft], dtype, atol, rtol, &ctx);
        }
    }
}

#[test]
fn timestep_embedding_formulas_match_adm_and_diffusers() {
    // dim 4, t = 1. ADM: f = [1, 10000^-1/2]; cos first.
    let adm = TimestepEmbedding::adm(4).row(1.0);
    let want = [1f32.cos(), 0.01f32.cos(), 1f32.sin(), 0.01f32.sin()];
    for (a, b) in adm.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "adm {adm:?} vs {want:?}");
    }
    // diffusers' function defaults: shift 1 (f = exp(-ln(1e4) j / (half - 1))), sin first.
    let dif = TimestepEmbedding::diffusers(5, false, 1.0).row(1.0);
    let want = [1f32.sin(), 1e-4f32.sin(), 1f32.cos(), 1e-4f32.cos(), 0.0];
    for (a, b) in dif.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "diffusers {dif:?} vs {want:?}");
    }
}

#[test]
fn timestep_embedding_matches_cpu() {
    let mut rng = Rng::new(18);
    let variants = [
        TimestepEmbedding::adm(320),
        TimestepEmbedding::adm(7),
        TimestepEmbedding::adm(1),
        TimestepEmbedding::diffusers(33, false, 1.0),
        TimestepEmbedding::diffusers(64, true, 0.0),
    ];
    for dtype in dtypes() {
        for op in variants {
            let op = TimestepEmbedding { dtype, ..op };
            let f16_rounding = if dtype == DType::F16 { 5e-4 } else { 0.0 };
            // t <= 1: arguments <= 1, so f32 exp/sin/cos errors (~1e-7) dominate.
            let small = HostTensor::from_fn([5], |i| i as f32 * 0.25);
            check_op(op, &[small], DType::F32, 2e-6 + f16_rounding, 0.0, "t<=1");
            // t up to 1000 (DDPM range): the f32 argument t * f carries ~1000 * few ulp of the
            // f32 exp (and ulp(1000) = 6e-5), while the reference is f64; hence 2e-3.
            let b = rng.range(1, 9);
            let big = HostTensor::from_fn([b], |_| (rng.next_u64() % 1000) as f32);
            check_op(op, &[big], DType::F32, 2e-3 + f16_rounding, 0.0, "t<=1000");
        }
    }
}

// y = x * (1 + scale) + shift in f32 on both sides; the GPU may contract to fma (1 ulp of values
// up to ~8); f16 storage adds the output rounding (relative 2^-11).
fn scale_shift_tol(dtype: DType) -> (f32, f32) {
    match dtype {
        DType::F16 => (1e-3, 1e-3),
        _ => (2e-6, 1e-6),
    }
}

#[test]
fn scale_shift_images_and_clips() {
    let mut rng = Rng::new(19);
    let cases: &[(bool, &[usize])] = &[
        (false, &[2, 3, 5, 7]),
        (false, &[1, 1, 1, 1]),
        (false, &[3, 4]),
        (false, &[2, 5, 3, 2, 2]),
        (true, &[2, 3, 4, 5, 3]),
        (true, &[1, 1, 1, 1, 1]),
        (true, &[2, 4, 3]),
        (true, &[2, 3, 4, 2, 4]), // spatial % 4 == 0: the vec4 kernel
    ];
    for dtype in dtypes() {
        let (atol, rtol) = scale_shift_tol(dtype);
        for &(clip, shape) in cases {
            let x = HostTensor::random(shape.to_vec(), rng.next_u64(), 2.0);
            let c = shape[if clip { 2 } else { 1 }];
            let emb = HostTensor::random([shape[0], 2 * c], rng.next_u64(), 1.5);
            let ctx = format!("scale_shift clip={clip} {shape:?}");
            check_op(ScaleShift { clip }, &[x, emb], dtype, atol, rtol, &ctx);
        }
    }
}

#[test]
fn binary_add_broadcasts_a_bc_embedding_over_clips() {
    // emb [B, C] viewed as [B, 1, C, 1, 1] (a free reshape) added to x [B, F, C, H, W].
    let (b, f, c, h, w) = (2, 3, 5, 4, 3);
    let g = gpu();
    for dtype in dtypes() {
        let x = HostTensor::random([b, f, c, h, w], 20, 2.0).rounded(dtype);
        let e = HostTensor::random([b, c], 21, 2.0).rounded(dtype);
        let xt = Tensor::upload(g, &x, dtype).unwrap();
        let et = Tensor::upload(g, &e, dtype)
            .unwrap()
            .reshape([b, 1, c, 1, 1])
            .unwrap();
        let got = run_op(g, Binary(BinaryKind::Add), &[&xt, &et]).unwrap()[0]
            .download(g)
            .unwrap();
        let want = HostTensor::from_fn([b, f, c, h, w], |i| {
            let (bi, ci) = (i / (f * c * h * w), (i / (h * w)) % c);
            x.data[i] + e.data[bi * c + ci]
        });
        // One f32 addition on both sides: exact in f32; f16 storage rounds the sum (2^-11).
        let tol = if dtype == DType::F16 { 1e-3 } else { 0.0 };
        assert_close(&got, &want, tol, tol, &format!("emb add {}", dtype.name()));
    }
}

fn infer_err(op: &dyn Op, inputs: &[TensorDesc]) -> String {
    match op.infer(inputs) {
        Ok(d) => panic!("{op:?} on {inputs:?} should fail, gave {d:?}"),
        Err(e) => e.to_string(),
    }
}

fn has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "`{msg}` should mention `{p}`");
    }
}

#[test]
fn bad_shapes_are_errors_naming_op_and_shapes() {
    let f = |s: &[usize]| TensorDesc::f32(s.to_vec());
    let e = infer_err(&Concat { axis: 1 }, &[f(&[2, 3, 4]), f(&[2, 3, 5])]);
    has(&e, &["concat", "[2, 3, 5]", "[2, 3, 4]"]);
    let e = infer_err(&Concat { axis: 0 }, &[f(&[2, 3]), f(&[2, 3, 1])]);
    has(&e, &["concat", "[2, 3, 1]"]);
    let e = infer_err(&Concat { axis: 3 }, &[f(&[2, 3]), f(&[2, 3])]);
    has(&e, &["concat", "axis 3"]);
    let e = infer_err(
        &Concat { axis: 0 },
        &[f(&[2]), TensorDesc::new([2], DType::F16)],
    );
    has(&e, &["concat", "f32", "f16"]);
    for perm in [vec![0, 0, 1], vec![0, 1], vec![0, 1, 3]] {
        let e = infer_err(&Permute { perm: perm.clone() }, &[f(&[2, 3, 4])]);
        has(&e, &["permute", &format!("{perm:?}"), "[2, 3, 4]"]);
    }
    let e = infer_err(
        &Permute {
            perm: (0..9).collect(),
        },
        &[f(&[1; 9])],
    );
    has(&e, &["permute", "rank <= 8"]);
    for (start, end) in [(2, 6), (3, 3), (4, 2)] {
        let e = infer_err(
            &Slice {
                axis: 1,
                start,
                end,
            },
            &[f(&[2, 5])],
        );
        has(&e, &["slice", &format!("{start}..{end}"), "size 5"]);
    }
    let e = infer_err(
        &Slice {
            axis: 2,
            start: 0,
            end: 1,
        },
        &[f(&[2, 5])],
    );
    has(&e, &["slice", "axis 2"]);
    has(&infer_err(&Upsample2x, &[f(&[4])]), &["upsample2x", "[4]"]);
    let e = infer_err(&EmbeddingGather, &[f(&[2, 3]), f(&[10, 4])]);
    has(&e, &["embedding_gather", "ids", "u32", "[2, 3] f32"]);
    let ids = TensorDesc::new([2, 3], DType::U32);
    let e = infer_err(&EmbeddingGather, &[ids, f(&[10, 4, 1])]);
    has(&e, &["embedding_gather", "[V, D]", "[10, 4, 1]"]);
    let e = infer_err(&MeanTokens, &[f(&[2, 3, 4]), f(&[2, 4])]);
    has(&e, &["mean_tokens", "[2, 3]", "[2, 4]"]);
    has(
        &infer_err(&MeanTokens, &[f(&[2, 3])]),
        &["mean_tokens", "[B, T, D]"],
    );
    let e = infer_err(&ScaleShift { clip: false }, &[f(&[2, 3, 4, 4]), f(&[2, 3])]);
    has(&e, &["scale_shift", "[2, 6]", "[2, 3]"]);
    let e = infer_err(
        &ScaleShift { clip: true },
        &[f(&[2, 5, 3, 4, 4]), f(&[2, 10])],
    );
    has(&e, &["scale_shift", "[2, 6]", "[2, 10]"]);
    let e = infer_err(&TimestepEmbedding::diffusers(2, false, 1.0), &[f(&[3])]);
    has(&e, &["timestep_embedding", "freq_shift"]);
    let e = infer_err(
        &TimestepEmbedding::adm(8),
        &[TensorDesc::new([3], DType::F16)],
    );
    has(&e, &["timestep_embedding", "[B] f32", "[3] f16"]);
    let e = infer_err(&Cast { to: DType::U32 }, &[f(&[3])]);
    has(&e, &["cast", "u32"]);
}

#[test]
fn bad_shapes_through_the_graph_are_errors_not_panics() {
    let g = gpu();
    let a = Tensor::upload(g, &HostTensor::zeros([2, 3]), DType::F32).unwrap();
    let b = Tensor::upload(g, &HostTensor::zeros([3, 3]), DType::F32).unwrap();
    let err = run_op(g, Concat { axis: 1 }, &[&a, &b]).unwrap_err();
    has(&err.to_string(), &["concat", "[3, 3]", "[2, 3]"]);
    let err = run_op(
        g,
        Slice {
            axis: 0,
            start: 1,
            end: 4,
        },
        &[&a],
    )
    .unwrap_err();
    has(&err.to_string(), &["slice", "1..4"]);
}

#[test]
fn spatial_soft_argmax_matches_its_reference_and_finds_peaks() {
    use ardup_gpu::ops::keypoints::SpatialSoftArgmax;
    let mut rng = Rng::new(31);
    // Odd sizes, one pixel, maps longer than a workgroup (65, 300 positions), many rows.
    let mut shapes = vec![
        vec![1, 1, 1, 1],
        vec![2, 3, 5, 7],
        vec![1, 1, 13, 5],
        vec![3, 2, 16, 16],
        vec![1, 4, 20, 15],
        vec![70, 1, 1, 3],
    ];
    shapes.push(random_shape(&mut rng, 4, 9));
    for dtype in dtypes() {
        for s in &shapes {
            // Logits up to +-40: the max subtraction must keep exp finite.
            let x = HostTensor::random(s.clone(), rng.next_u64(), 40.0);
            let tol = if dtype == DType::F16 { 2e-3 } else { 2e-5 };
            check_op(
                SpatialSoftArgmax,
                &[x],
                dtype,
                tol,
                0.0,
                &format!("soft argmax {s:?}"),
            );
        }
    }
    // A sharp peak at (row 2, column 4) of a 5x7 map reads as that pixel's centre; a flat map
    // as the middle.
    let (h, w) = (5usize, 7usize);
    let mut data = vec![0.0; 2 * h * w];
    data[2 * w + 4] = 60.0;
    let x = HostTensor::new([1, 2, h, w], data).unwrap();
    let g = gpu();
    let t = Tensor::upload(g, &x, DType::F32).unwrap();
    let got = run_op(g, SpatialSoftArgmax, &[&t]).unwrap()[0]
        .download(g)
        .unwrap();
    let want = [9.0 / 7.0 - 1.0, 5.0 / 5.0 - 1.0, 0.0, 0.0];
    for (a, b) in got.data.iter().zip(want) {
        assert!((a - b).abs() < 1e-5, "{:?} vs {want:?}", got.data);
    }
    for bad in [vec![2, 3, 4], vec![1, 0, 3, 3]] {
        let err = SpatialSoftArgmax
            .infer(&[TensorDesc::new(bad.clone(), DType::F32)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("[B, K, H, W]"), "{bad:?}: {err}");
    }
}
