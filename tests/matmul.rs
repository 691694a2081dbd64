mod common;

use ardup_gpu::gpu::{Gpu, GpuOptions};
use ardup_gpu::graph::run_op;
use ardup_gpu::ops::elementwise::UnaryKind;
use ardup_gpu::ops::matmul::{Matmul, Tiles};
use ardup_gpu::ops::{self, Op};
use ardup_gpu::tensor::{DType, HostTensor, Tensor, TensorDesc};
use common::{check_op, dtypes, Rng};

// Inputs are uniform in [-1, 1), so each output is a sum of K products of |x| <= 1 with a typical
// magnitude ~sqrt(K)/3. f32 summation-order differences (GPU blocks vs the CPU's sequential sum)
// grow like sqrt(K) * eps * |terms|: 2e-6 * sqrt(K) leaves ~10x margin over that.
// f16 storage: check_op rounds the inputs to f16 for the reference too, so only the f16 rounding of
// the output (relative 2^-11 ~ 4.9e-4) is added: rtol 1e-3.
fn tol(dtype: DType, k: usize) -> (f32, f32) {
    let atol = 2e-6 * (k.max(1) as f32).sqrt();
    match dtype {
        DType::F32 => (atol, 2e-6),
        _ => (atol, 1e-3),
    }
}

/// The adapter's own tile-table entry only (each variant is a pipeline to JIT on lavapipe).
fn auto(op: Matmul) -> Vec<(String, Matmul)> {
    vec![("auto".into(), op)]
}

/// Every kernel forced, so on lavapipe the GPU (workgroup-memory) path is exercised too, the
/// register kernel with column blocks across invocations (wg_x > 1) and a single row quad, and the
/// vec4 kernel (or its fallback) on any adapter.
fn forced(op: Matmul) -> Vec<(String, Matmul)> {
    vec![
        ("tiled".into(), op.with_tiles(Tiles::Workgroup)),
        (
            "reg 4x16".into(),
            op.with_tiles(Tiles::Register {
                wg: 16,
                wg_x: 1,
                rq: 1,
                cq: 4,
            }),
        ),
        (
            "v8 wg_x 4".into(),
            op.with_tiles(Tiles::Vec8 { wg: 16, wg_x: 4 }),
        ),
        (
            "reg 8x8 wg_x 4".into(),
            op.with_tiles(Tiles::Register {
                wg: 32,
                wg_x: 4,
                rq: 2,
                cq: 2,
            }),
        ),
    ]
}

fn shape_of(batch: &[usize], r: usize, c: usize) -> Vec<usize> {
    let mut s = batch.to_vec();
    s.extend([r, c]);
    s
}

/// Runs `op` on a [a_batch.., M, K] x b [b_batch.., K, N] (stored as the transposes say) against
/// the CPU reference, for every kernel variant and storage dtype.
fn check(op: Matmul, a_batch: &[usize], b_batch: &[usize], m: usize, n: usize, k: usize) {
    check_with(auto, op, a_batch, b_batch, m, n, k);
}

fn check_with(
    variants: fn(Matmul) -> Vec<(String, Matmul)>,
    op: Matmul,
    a_batch: &[usize],
    b_batch: &[usize],
    m: usize,
    n: usize,
    k: usize,
) {
    let mut rng = Rng::new((m * 31 + n * 7 + k) as u64);
    let a = if op.trans_a { (k, m) } else { (m, k) };
    let b = if op.trans_b { (n, k) } else { (k, n) };
    let mut inputs = vec![
        HostTensor::random(shape_of(a_batch, a.0, a.1), rng.next_u64(), 1.0),
        HostTensor::random(shape_of(b_batch, b.0, b.1), rng.next_u64(), 1.0),
    ];
    if op.bias {
        inputs.push(HostTensor::random([n], rng.next_u64(), 1.0));
    }
    for dtype in dtypes() {
        let (atol, rtol) = tol(dtype, k);
        for (name, v) in variants(op) {
            let ctx = format!(
                "{name} ta={} tb={} act={:?} a {a_batch:?} b {b_batch:?} M={m} N={n} K={k}",
                op.trans_a, op.trans_b, op.act
            );
            check_op(v, &inputs, dtype, atol, rtol, &ctx);
        }
    }
}

fn transposed(trans_a: bool, trans_b: bool) -> Matmul {
    Matmul {
        trans_a,
        trans_b,
        ..Matmul::default()
    }
}

#[test]
fn odd_and_unit_sizes_all_transposes() {
    let sizes = [
        (1, 1, 1),
        (1, 37, 5),
        (61, 1, 8),
        (37, 61, 127),
        (132, 72, 20),
    ];
    for (m, n, k) in sizes {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            check(transposed(ta, tb), &[], &[], m, n, k);
        }
    }
}

#[test]
fn forced_kernels_match_cpu() {
    for (m, n, k, ta, tb) in [
        (37, 61, 127, false, false),
        (70, 66, 20, true, true),
        (1, 5, 3, true, false),
    ] {
        check_with(forced, transposed(ta, tb), &[], &[], m, n, k);
    }
    check_with(forced, Matmul::linear(), &[2], &[], 9, 13, 8);
}

#[test]
fn random_shapes_match_cpu() {
    let mut rng = Rng::new(7);
    for _ in 0..3 {
        let (m, n, k) = (rng.range(1, 90), rng.range(1, 90), rng.range(1, 150));
        let op = transposed(rng.range(0, 1) == 1, rng.range(0, 1) == 1);
        check(op, &[], &[], m, n, k);
    }
}

#[test]
fn batch_dims_broadcast() {
    // Shared weight (b without batch dims), stretched dims on both sides, and batched b.
    check(Matmul::default(), &[2, 3], &[], 13, 12, 9);
    check(transposed(false, true), &[2, 1], &[1, 3], 5, 8, 12);
    check(transposed(true, false), &[4], &[4], 8, 7, 6);
}

#[test]
fn bias_and_each_activation() {
    let acts = [
        UnaryKind::Identity,
        UnaryKind::Silu,
        UnaryKind::GeluErf,
        UnaryKind::GeluTanh,
        UnaryKind::QuickGelu,
        UnaryKind::Affine {
            alpha: -1.5,
            beta: 0.25,
        },
        UnaryKind::Relu,
        UnaryKind::Sigmoid,
    ];
    for (i, act) in acts.into_iter().enumerate() {
        let op = Matmul {
            alpha: 0.5,
            ..Matmul::linear().with_act(act)
        };
        check(op, &[], &[], 9 + i, 20, 33);
    }
    check(
        Matmul {
            bias: true,
            ..Matmul::default()
        },
        &[2],
        &[],
        6,
        5,
        4,
    );
}

#[test]
fn linear_is_x_times_w_transposed_plus_b() {
    // Checked by hand, independent of the CPU reference: x [1, 2], W [3, 2], b [3].
    let g = common::gpu();
    let x = HostTensor::new([1, 2], vec![1.0, 2.0]).unwrap();
    let w = HostTensor::new([3, 2], vec![1.0, 0.0, 0.0, 1.0, 1.0, 1.0]).unwrap();
    let b = HostTensor::new([3], vec![10.0, 20.0, 30.0]).unwrap();
    let t: Vec<Tensor> = [&x, &w, &b]
        .iter()
        .map(|h| Tensor::upload(g, h, DType::F32).unwrap())
        .collect();
    let y = run_op(g, Matmul::linear(), &[&t[0], &t[1], &t[2]]).unwrap();
    let y = y[0].download(g).unwrap();
    assert_eq!(y.shape, vec![1, 3]);
    assert_eq!(y.data, vec![11.0, 22.0, 33.0]);
}

fn infer_err(op: Matmul, shapes: &[&[usize]]) -> String {
    let descs: Vec<_> = shapes.iter().map(|s| TensorDesc::f32(s.to_vec())).collect();
    op.infer(&descs)
        .expect_err("bad shapes must be rejected")
        .to_string()
}

#[test]
fn bad_shapes_are_errors() {
    let e = infer_err(Matmul::default(), &[&[3, 4], &[5, 6]]);
    assert!(e.contains("K = 4") && e.contains("K = 5"), "{e}");
    let e = infer_err(Matmul::linear(), &[&[3, 4], &[6, 4], &[5]]);
    assert!(e.contains("bias must be [6]"), "{e}");
    let e = infer_err(Matmul::default(), &[&[2, 3, 4], &[3, 4, 5]]);
    assert!(e.contains("cannot broadcast"), "{e}");
    let e = infer_err(Matmul::default(), &[&[4], &[4, 5]]);
    assert!(e.contains("at least 2 dims"), "{e}");
    let e = infer_err(Matmul::linear(), &[&[3, 4], &[6, 4]]);
    assert!(e.contains("expects 3 inputs"), "{e}");

    // The same through the GPU path: an error, not a panic.
    let g = common::gpu();
    let a = Tensor::upload(g, &HostTensor::zeros([3, 4]), DType::F32).unwrap();
    let b = Tensor::upload(g, &HostTensor::zeros([5, 6]), DType::F32).unwrap();
    let err = run_op(g, Matmul::default(), &[&a, &b]).unwrap_err();
    assert!(err.to_string().contains("inner dims differ"), "{err}");
}

#[test]
fn many_workgroups_fold_into_the_grid() {
    // 70000 batch matrices of 1x1: more workgroups than one grid dimension allows.
    let g = common::gpu();
    let batch = g.limits.max_compute_workgroups_per_dimension as usize + 4465;
    let mut rng = Rng::new(3);
    let a = HostTensor::random([batch, 1, 3], rng.next_u64(), 1.0);
    let b = HostTensor::random([batch, 3, 1], rng.next_u64(), 1.0);
    check_op(
        Matmul::default().with_tiles(Tiles::Workgroup),
        &[a, b],
        DType::F32,
        tol(DType::F32, 3).0,
        2e-6,
        "folded grid",
    );
}

/// The entry point the plan picks for this op and shape.
fn planned_entry(op: Matmul, a: &[usize], b: &[usize]) -> &'static str {
    planned_entry_on(common::gpu(), op, a, b)
}

fn planned_entry_on(gpu: &Gpu, op: Matmul, a: &[usize], b: &[usize]) -> &'static str {
    let mut descs = vec![TensorDesc::f32(a.to_vec()), TensorDesc::f32(b.to_vec())];
    if op.bias {
        let n = if op.trans_b {
            b[b.len() - 2]
        } else {
            b[b.len() - 1]
        };
        descs.push(TensorDesc::f32(vec![n]));
    }
    let out = op.infer(&descs).unwrap();
    let plan = op.plan(gpu, &descs, &out).unwrap();
    plan.dispatches[0].entry
}

#[test]
fn vec4_kernel_only_where_quads_are_aligned() {
    let v8 = Matmul::default().with_tiles(Tiles::Vec8 { wg: 64, wg_x: 1 });
    assert_eq!(planned_entry(v8, &[16, 8], &[8, 16]), "mm_v8");
    // Ragged M and N % 8 == 4 still read aligned quads.
    assert_eq!(planned_entry(v8, &[13, 8], &[8, 12]), "mm_v8");
    // K, N (b's contiguous axis) or, transposed, M not a multiple of 4: the guarded kernel.
    assert_eq!(planned_entry(v8, &[16, 6], &[6, 16]), "mm_reg");
    assert_eq!(planned_entry(v8, &[16, 8], &[8, 18]), "mm_reg");
    let ta = Matmul {
        trans_a: true,
        ..v8
    };
    assert_eq!(planned_entry(ta, &[8, 14], &[8, 16]), "mm_reg");
    // Linear layout: N is free (b is read along K), K must be a multiple of 4.
    let tb = Matmul {
        trans_b: true,
        ..v8
    };
    assert_eq!(planned_entry(tb, &[16, 8], &[13, 8]), "mm_v8_scalar");
    assert_eq!(planned_entry(tb, &[16, 10], &[13, 10]), "mm_reg");
}

fn vec8_default(op: Matmul) -> Vec<(String, Matmul)> {
    vec![(
        "v8 wg 64".into(),
        op.with_tiles(Tiles::Vec8 { wg: 64, wg_x: 1 }),
    )]
}

/// Both lane layouts: invocations of a workgroup down the rows, and across the columns.
fn vec8(op: Matmul) -> Vec<(String, Matmul)> {
    vec![
        (
            "v8 wg 64".into(),
            op.with_tiles(Tiles::Vec8 { wg: 64, wg_x: 1 }),
        ),
        (
            "v8 wg_x 8".into(),
            op.with_tiles(Tiles::Vec8 { wg: 64, wg_x: 8 }),
        ),
    ]
}

#[test]
fn vec4_kernel_edges_and_near_misses() {
    // Exact blocks, ragged last row/column blocks (clamped loads, skipped stores), N % 8 == 4,
    // single rows/columns, and shapes that just miss the vec4 path (K or N one off).
    let sizes = [(61, 36, 20), (1, 4, 4), (20, 28, 13), (17, 33, 16)];
    for (m, n, k) in sizes {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            check_with(vec8_default, transposed(ta, tb), &[], &[], m, n, k);
        }
    }
}

#[test]
fn vec4_kernel_epilogue_and_batches() {
    // Vector stores with bias (N % 4 == 0) and element stores (N = 13, read along K).
    let op = Matmul {
        alpha: 0.5,
        ..Matmul::linear().with_act(UnaryKind::Silu)
    };
    check_with(vec8, op, &[2], &[], 19, 24, 12);
    check_with(vec8, op, &[], &[], 9, 13, 8);
    check_with(vec8, transposed(true, false), &[3], &[1], 12, 16, 8);
    check_with(vec8, Matmul::default(), &[2, 1], &[1, 2], 9, 8, 4);
}

const SG_TABLE: Tiles = Tiles::Subgroup8 {
    sg_x: 4,
    sg_y: 2,
    rows: 64,
};

/// The subgroup kernels (64- and 32-row blocks) as the lavapipe table has them, and with one
/// subgroup per workgroup (more workgroups, each block edge inside the matrix).
fn subgroup(op: Matmul) -> Vec<(String, Matmul)> {
    let sg = |sg_x, sg_y, rows| Tiles::Subgroup8 { sg_x, sg_y, rows };
    vec![
        ("sg 4x2 r64".into(), op.with_tiles(SG_TABLE)),
        ("sg 4x2 r32".into(), op.with_tiles(sg(4, 2, 32))),
        ("sg 1x1 r64".into(), op.with_tiles(sg(1, 1, 64))),
        ("sg 1x1 r32".into(), op.with_tiles(sg(1, 1, 32))),
    ]
}

fn has_8_lane_subgroups(gpu: &Gpu) -> bool {
    gpu.supports_subgroups() && gpu.info.subgroup_min_size == 8 && gpu.info.subgroup_max_size == 8
}

#[test]
fn subgroup_kernel_edges_and_transposes() {
    // Whole blocks, ragged row and column blocks (M, N not multiples of 32 / 64, N % 8 == 4),
    // single rows, K one quad deep, and a second 64-row block that ends inside its fifth group
    // of eight stored rows (97 = 64 + 33).
    let sizes = [
        (64, 128, 8),
        (61, 36, 20),
        (1, 4, 4),
        (33, 68, 12),
        (97, 20, 8),
    ];
    for (m, n, k) in sizes {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            check_with(subgroup, transposed(ta, tb), &[], &[], m, n, k);
        }
    }
}

#[test]
fn subgroup_kernel_epilogue_and_batches() {
    let op = Matmul {
        alpha: 0.5,
        ..Matmul::linear().with_act(UnaryKind::GeluTanh)
    };
    // Bias + activation with N % 4 == 0 and N = 13 (the Linear layout reads b along K).
    check_with(subgroup, op, &[2], &[], 19, 24, 12);
    check_with(subgroup, op, &[], &[], 40, 13, 8);
    let affine = Matmul::linear().with_act(UnaryKind::Affine {
        alpha: -1.5,
        beta: 0.25,
    });
    check_with(subgroup, affine, &[], &[], 9, 72, 16);
    // Broadcast batch dims on both sides, and a transposed batched a.
    check_with(subgroup, Matmul::default(), &[2, 1], &[1, 3], 36, 8, 4);
    check_with(subgroup, transposed(true, false), &[3], &[1], 12, 16, 8);
}

#[test]
fn table_subgroup_tiles_shrink_to_small_outputs() {
    // The UNet's token-major qkv: frames [6, C = 64, T] read transposed, times the packed weight
    // [64, 192], at T = 16 and 64 tokens; then a matrix smaller than one subgroup's block.
    let op = Matmul {
        trans_a: true,
        bias: true,
        ..Matmul::default()
    };
    let g = common::gpu();
    let table = g.class == ardup_gpu::gpu::AdapterClass::Lavapipe && has_8_lane_subgroups(g);
    // (M, N, K, subgroups, entry): 64 tokens fill one 64-row block, so three subgroups.
    let cases = [
        (16, 192, 64, 3, "mm_sg8"),
        (64, 192, 64, 3, "mm_sg8_r64"),
        (12, 20, 8, 1, "mm_sg8"),
    ];
    for (m, n, k, subgroups, entry) in cases {
        let descs = [
            TensorDesc::f32([6, k, m]),
            TensorDesc::f32([k, n]),
            TensorDesc::f32([n]),
        ];
        let out = op.infer(&descs).unwrap();
        let plan = op.plan(g, &descs, &out).unwrap();
        let d = &plan.dispatches[0];
        if table && m % 4 == 0 {
            let wg = d.constants.iter().find(|(c, _)| c == "WG").map(|c| c.1);
            assert_eq!(d.entry, entry, "M={m} N={n}");
            assert_eq!(
                wg,
                Some(8.0 * subgroups as f64),
                "M={m} N={n}: 8 lanes x {subgroups}"
            );
        }
        check(op, &[6], &[], m, n, k);
    }
}

#[test]
fn subgroup_kernel_only_with_8_lane_subgroups_and_aligned_quads() {
    let sg = Matmul::default().with_tiles(SG_TABLE);
    let g = common::gpu();
    let subgroups = has_8_lane_subgroups(g);
    let aligned = |entry| if subgroups { entry } else { "mm_v8" };
    assert_eq!(planned_entry(sg, &[16, 8], &[8, 16]), aligned("mm_sg8_r64"));
    // The table's own pick: 32-row blocks for 16 rows, 64-row blocks for 128.
    let table = |m| {
        if g.class == ardup_gpu::gpu::AdapterClass::Lavapipe {
            aligned(if m > 32 { "mm_sg8_r64" } else { "mm_sg8" })
        } else {
            "mm_tiled"
        }
    };
    assert_eq!(
        planned_entry(Matmul::default(), &[16, 8], &[8, 16]),
        table(16)
    );
    assert_eq!(
        planned_entry(Matmul::default(), &[128, 8], &[8, 16]),
        table(128)
    );
    // No aligned vec4 path: mm_v8's guarded fallback.
    assert_eq!(planned_entry(sg, &[16, 6], &[6, 16]), "mm_reg");
    assert_eq!(planned_entry(sg, &[16, 8], &[8, 18]), "mm_reg");
}

#[test]
fn without_subgroups_the_subgroup_entry_runs_the_vec4_kernel() {
    // What ARDUP_NO_SUBGROUPS=1 gives: a device without the SUBGROUP feature, where matmul_sg.wgsl
    // would not compile; the same product must still be right.
    let options = GpuOptions {
        no_subgroups: true,
        ..GpuOptions::from_env()
    };
    let g = Gpu::new(&options).expect("a wgpu adapter");
    assert!(!g.supports_subgroups());
    let op = Matmul::linear().with_tiles(SG_TABLE);
    assert_eq!(planned_entry_on(&g, op, &[37, 12], &[20, 12]), "mm_v8");
    let mut rng = Rng::new(11);
    let inputs = [
        HostTensor::random([37, 12], rng.next_u64(), 1.0),
        HostTensor::random([20, 12], rng.next_u64(), 1.0),
        HostTensor::random([20], rng.next_u64(), 1.0),
    ];
    let t: Vec<Tensor> = inputs
        .iter()
        .map(|h| Tensor::upload(&g, h, DType::F32).unwrap())
        .collect();
    let y = run_op(&g, op, &[&t[0], &t[1], &t[2]]).unwrap();
    let got = y[0].download(&g).unwrap();
    let refs: Vec<&HostTensor> = inputs.iter().collect();
    let want = ops::run_cpu(&op, &refs).unwrap();
    let (atol, rtol) = tol(DType::F32, 12);
    common::assert_close(&got, &want[0], atol, rtol, "no subgroups");
}
