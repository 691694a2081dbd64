mod common;

use ardup_gpu::error::Error;
use ardup_gpu::graph::run_op;
use ardup_gpu::ops::conv::{
    pack_conv_weight, Conv2d, ConvInputs, ConvTile, Padding, TemporalConv1d, WeightLayout,
};
use ardup_gpu::ops::elementwise::UnaryKind;
use ardup_gpu::ops::{self, Op};
use ardup_gpu::tensor::{DType, HostTensor, Tensor, TensorDesc};
use common::{check_op, dtypes, gpu, Rng};

// f32: GPU and CPU sum the K = Cin*k*k products in different orders; with inputs and weights in
// [-1, 1] the rounding difference grows like eps * sqrt(K) * |partial sums|, so 1e-5 * sqrt(K).
// f16 storage: both sides see the same f16-rounded inputs, the GPU output is then rounded to
// f16 (relative 2^-11 ~ 4.9e-4), hence rtol 1e-3 on top of the f32 term.
fn tol(dtype: DType, k: usize) -> (f32, f32) {
    let atol = 1e-5 * (k as f32).sqrt();
    match dtype {
        DType::F16 => (atol, 1e-3),
        _ => (atol, 1e-5),
    }
}

const TILES: [ConvTile; 4] = [
    ConvTile::Register { tp: 8, tc4: 2 },
    ConvTile::Register { tp: 4, tc4: 1 },
    ConvTile::Workgroup,
    ConvTile::Subgroup8,
];

struct Case {
    n: usize,
    c1: usize,
    c2: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
}

/// Inputs in the op's order, weights in the op's layout.
fn conv_inputs(op: &Conv2d, c: &Case, rng: &mut Rng) -> Vec<HostTensor> {
    let x = HostTensor::random([c.n, c.c1, c.h, c.w], rng.next_u64(), 1.0);
    let x2 = op
        .concat
        .then(|| HostTensor::random([c.n, c.c2, c.h, c.w], rng.next_u64(), 1.0));
    let w = HostTensor::random([c.cout, c.c1 + c.c2, c.k, c.k], rng.next_u64(), 1.0);
    let weight = match op.weight {
        WeightLayout::Torch => w,
        WeightLayout::Packed { .. } => pack_conv_weight(&w).unwrap(),
    };
    let bias = op
        .bias
        .then(|| HostTensor::random([c.cout], rng.next_u64(), 1.0));
    let mut inputs = ConvInputs {
        x,
        x2,
        weight,
        bias,
        residual: None,
    };
    if op.residual {
        // The residual's shape is the output's, which needs every input but itself.
        let (probe, others) = op.with_inputs(inputs.clone());
        let descs: Vec<_> = others.iter().map(|h| h.desc(DType::F32)).collect();
        let out = probe.infer(&descs).unwrap().remove(0);
        inputs.residual = Some(HostTensor::random(out.shape, rng.next_u64(), 1.0));
    }
    inputs.positional(op.name(), &op.input_slots()).unwrap()
}

fn run_case(op: Conv2d, c: &Case, rng: &mut Rng, dtype: DType) {
    let inputs = conv_inputs(&op, c, rng);
    let (atol, rtol) = tol(dtype, (c.c1 + c.c2) * c.k * c.k);
    let ctx = format!(
        "n{} c{}+{} -> {} {}x{} k{} s{} {:?} {:?} tile {:?} act {:?} bias {} res {}",
        c.n,
        c.c1,
        c.c2,
        c.cout,
        c.h,
        c.w,
        c.k,
        op.stride,
        op.padding,
        op.weight,
        op.tile,
        op.act,
        op.bias,
        op.residual
    );
    check_op(op, &inputs, dtype, atol, rtol, &ctx);
}

#[test]
fn conv2d_random_shapes_match_cpu() {
    let mut rng = Rng::new(11);
    let paddings = [Padding::Pad(0), Padding::Pad(1), Padding::DownAsym];
    let acts = [
        UnaryKind::Identity,
        UnaryKind::Silu,
        UnaryKind::Affine {
            alpha: -0.5,
            beta: 0.25,
        },
    ];
    for dtype in dtypes() {
        for i in 0..12 {
            let k = [1, 3][i % 2];
            let stride = [1, 2][(i / 2) % 2];
            let padding = paddings[i % 3];
            let mut op = Conv2d::new(stride, padding);
            op.concat = rng.range(0, 2) == 0;
            op.bias = rng.range(0, 1) == 1;
            op.residual = rng.range(0, 1) == 1;
            op.act = acts[rng.range(0, 2)];
            op.tile = Some(TILES[i % 3]);
            let c = Case {
                n: rng.range(1, 3),
                c1: rng.range(1, 9),
                c2: if op.concat { rng.range(1, 6) } else { 0 },
                cout: rng.range(1, 13),
                // Down to 1x1 images where the padding leaves room for the kernel.
                h: rng.range(if padding == Padding::Pad(0) { k } else { 1 }, 11),
                w: rng.range(if padding == Padding::Pad(0) { k } else { 1 }, 13),
                k,
            };
            if rng.range(0, 1) == 1 {
                op.weight = WeightLayout::Packed { cout: c.cout };
            }
            run_case(op, &c, &mut rng, dtype);
        }
    }
}

#[test]
fn conv2d_wide_layers_and_per_clip_bias_on_every_tile() {
    let mut rng = Rng::new(16);
    for tile in TILES {
        // Both subgroup blocks (64 and 32 channels) with ragged pixel and channel tails.
        for (cout, n, h, w) in [(64, 2, 9, 7), (96, 1, 5, 5), (70, 3, 4, 3), (128, 1, 3, 11)] {
            let mut op = Conv2d::new(1, Padding::Pad(1));
            (op.bias, op.residual, op.tile) = (true, true, Some(tile));
            op.weight = WeightLayout::Packed { cout };
            let c = Case {
                n,
                c1: 5,
                c2: 0,
                cout,
                h,
                w,
                k: 3,
            };
            run_case(op, &c, &mut rng, DType::F32);
        }
        // A bias row per clip of 3 frames (the ResBlock's embedding), split over dispatches too.
        for split in [None, Some(3 * 4 * 5 * 6 * 4 + 256)] {
            let mut op = Conv2d::new(1, Padding::Pad(1));
            (op.bias, op.bias_frames, op.tile) = (true, 3, Some(tile));
            op.max_binding_bytes = split;
            let (n, cin, cout, h, w) = (6, 3, 4, 5, 6);
            let inputs = vec![
                HostTensor::random([n, cin, h, w], rng.next_u64(), 1.0),
                HostTensor::random([cout, cin, 3, 3], rng.next_u64(), 1.0),
                HostTensor::random([2, cout], rng.next_u64(), 1.0),
            ];
            let (atol, rtol) = tol(DType::F32, cin * 9);
            let ctx = format!("per-clip bias {tile:?} split {split:?}");
            check_op(op, &inputs, DType::F32, atol, rtol, &ctx);
        }
    }
    let mut op = Conv2d::new(1, Padding::Pad(1));
    (op.bias, op.bias_frames) = (true, 4);
    let descs = [
        TensorDesc::f32([6, 3, 5, 5]),
        TensorDesc::f32([4, 3, 3, 3]),
        TensorDesc::f32([1, 4]),
    ];
    let e = op.infer(&descs).unwrap_err().to_string();
    assert!(e.contains("divisible") && e.contains("N = 6"), "{e}");
    op.bias_frames = 3;
    let e = op.infer(&descs).unwrap_err().to_string();
    assert!(e.contains("[2, 4]") && e.contains("[1, 4]"), "{e}");
}

#[test]
fn conv2d_unet_and_vae_shapes_on_every_tile() {
    let mut rng = Rng::new(12);
    for tile in TILES {
        // UNet skip: virtual concat of unequal halves, SiLU-free conv with bias and residual.
        let mut op = Conv2d::new(1, Padding::Pad(1));
        (op.concat, op.bias, op.residual, op.tile) = (true, true, true, Some(tile));
        op.weight = WeightLayout::Packed { cout: 20 };
        let c = Case {
            n: 2,
            c1: 24,
            c2: 9,
            cout: 20,
            h: 9,
            w: 7,
            k: 3,
        };
        run_case(op, &c, &mut rng, DType::F32);
        // VAE downsample: asymmetric pad, stride 2, even and odd sizes.
        for (h, w) in [(8, 8), (9, 5)] {
            let mut op = Conv2d::new(2, Padding::DownAsym);
            (op.bias, op.tile) = (true, Some(tile));
            let c = Case {
                n: 1,
                c1: 16,
                c2: 0,
                cout: 16,
                h,
                w,
                k: 3,
            };
            run_case(op, &c, &mut rng, DType::F32);
        }
        // 1x1 images and a 1x1 kernel with SiLU (size-1 dims everywhere but channels).
        for k in [1, 3] {
            let mut op = Conv2d::new(1, Padding::Pad(k / 2));
            (op.act, op.tile) = (UnaryKind::Silu, Some(tile));
            let c = Case {
                n: 3,
                c1: 5,
                c2: 0,
                cout: 70,
                h: 1,
                w: 1,
                k,
            };
            run_case(op, &c, &mut rng, DType::F32);
        }
    }
}

#[test]
fn conv2d_fused_epilogue_order_is_act_then_residual() {
    // 1x1 conv with weight 2 on a single pixel: out = silu(2 * x + b) + r, computed by hand so
    // the CPU reference itself is checked, not just compared with the kernel.
    let mut op = Conv2d::new(1, Padding::Pad(0));
    (op.bias, op.residual, op.act) = (true, true, UnaryKind::Silu);
    let x = HostTensor::new([1, 1, 1, 2], vec![0.5, -1.0]).unwrap();
    let w = HostTensor::new([1, 1, 1, 1], vec![2.0]).unwrap();
    let b = HostTensor::new([1], vec![0.25]).unwrap();
    let r = HostTensor::new([1, 1, 1, 2], vec![10.0, 20.0]).unwrap();
    let silu = |v: f32| v / (1.0 + (-v).exp());
    let want = [silu(1.25) + 10.0, silu(-1.75) + 20.0];
    let got = ops::run_cpu(&op, &[&x, &w, &b, &r]).unwrap().remove(0);
    for (g, e) in got.data.iter().zip(want) {
        assert!((g - e).abs() < 1e-6, "cpu {g} vs hand {e}");
    }
    check_op(op, &[x, w, b, r], DType::F32, 1e-6, 1e-6, "epilogue");
}

#[test]
fn conv2d_splits_batch_over_the_binding_limit() {
    let mut rng = Rng::new(13);
    for dtype in dtypes() {
        for tile in [TILES[0], TILES[2]] {
            let mut op = Conv2d::new(1, Padding::Pad(1));
            (op.concat, op.bias, op.residual, op.tile) = (true, true, true, Some(tile));
            // Odd per-image sizes so chunk starts are not binding-aligned and need shifts.
            let c = Case {
                n: 5,
                c1: 3,
                c2: 2,
                cout: 5,
                h: 7,
                w: 5,
                k: 3,
            };
            let per_image = (c.c1 * c.h * c.w * dtype.size()) as u64;
            op.max_binding_bytes = Some(2 * per_image + 256);
            let inputs = conv_inputs(&op, &c, &mut rng);
            let descs: Vec<_> = inputs.iter().map(|h| h.desc(dtype)).collect();
            let outs = op.infer(&descs).unwrap();
            let plan = op.plan(gpu(), &descs, &outs).unwrap();
            assert!(
                plan.dispatches.len() >= 3,
                "expected a split, got {}",
                plan.dispatches.len()
            );
            let (atol, rtol) = tol(dtype, 45);
            check_op(op, &inputs, dtype, atol, rtol, &format!("split {tile:?}"));
        }
    }
}

#[test]
fn conv2d_single_image_over_the_limit_is_a_binding_error() {
    let mut op = Conv2d::new(1, Padding::Pad(1));
    op.max_binding_bytes = Some(1024);
    let descs = [
        TensorDesc::f32([2, 4, 16, 16]),
        TensorDesc::f32([4, 4, 3, 3]),
    ];
    let outs = op.infer(&descs).unwrap();
    match op.plan(gpu(), &descs, &outs) {
        Err(Error::BindingLimit { tensor, limit, .. }) => {
            assert!(
                tensor.contains('x') || tensor.contains("output"),
                "{tensor}"
            );
            assert_eq!(limit, 1024);
        }
        other => panic!("expected BindingLimit, got {other:?}"),
    }
}

#[test]
fn conv2d_rejects_bad_shapes() {
    let mut op = Conv2d::new(1, Padding::Pad(1));
    op.concat = true;
    let bad_weight = [
        TensorDesc::f32([1, 3, 8, 8]),
        TensorDesc::f32([1, 4, 8, 8]),
        TensorDesc::f32([6, 6, 3, 3]),
    ];
    let e = op.infer(&bad_weight).unwrap_err().to_string();
    assert!(
        e.contains("conv2d") && e.contains("3 + 4") && e.contains("[6, 6, 3, 3]"),
        "{e}"
    );

    let mut op = Conv2d::new(2, Padding::Pad(1));
    op.residual = true;
    let bad_res = [
        TensorDesc::f32([1, 3, 8, 8]),
        TensorDesc::f32([5, 3, 3, 3]),
        TensorDesc::f32([1, 5, 8, 8]),
    ];
    let e = op.infer(&bad_res).unwrap_err().to_string();
    assert!(
        e.contains("[1, 5, 4, 4]") && e.contains("[1, 5, 8, 8]"),
        "{e}"
    );

    let e = Conv2d::new(1, Padding::Pad(1))
        .infer(&[TensorDesc::f32([1, 3, 8, 8]), TensorDesc::f32([5, 3, 5, 5])])
        .unwrap_err()
        .to_string();
    assert!(e.contains("kernel size"), "{e}");

    // The GPU path reports the same error instead of panicking.
    let g = gpu();
    let x = Tensor::upload(g, &HostTensor::zeros([1, 3, 4, 4]), DType::F32).unwrap();
    let w = Tensor::upload(g, &HostTensor::zeros([2, 5, 3, 3]), DType::F32).unwrap();
    assert!(run_op(g, Conv2d::new(1, Padding::Pad(1)), &[&x, &w]).is_err());
}

#[test]
fn temporal_conv_matches_cpu() {
    let mut rng = Rng::new(14);
    for dtype in dtypes() {
        for f in [1, 2, 6] {
            let op = TemporalConv1d::new(f != 2);
            let (b, cin, cout) = (rng.range(1, 2), rng.range(1, 7), rng.range(1, 9));
            let (h, w) = (rng.range(1, 5), rng.range(1, 7));
            let kt = if f == 6 { 5 } else { 3 };
            let mut inputs = vec![
                HostTensor::random([b, f, cin, h, w], rng.next_u64(), 1.0),
                HostTensor::random([cout, cin, kt], rng.next_u64(), 1.0),
            ];
            if op.bias {
                inputs.push(HostTensor::random([cout], rng.next_u64(), 1.0));
            }
            let (atol, rtol) = tol(dtype, cin * kt);
            let ctx = format!("temporal b{b} f{f} c{cin}->{cout} {h}x{w} kt{kt}");
            check_op(op, &inputs, dtype, atol, rtol, &ctx);
        }
    }
}

#[test]
fn temporal_conv_fused_epilogue_and_packed_weights_on_every_kernel() {
    use ardup_gpu::ops::conv::pack_temporal_weight;
    let mut rng = Rng::new(17);
    // (tile, frame GEMM allowed): the frame GEMM, conv2d's subgroup kernel, the plain kernel.
    let paths = [
        (ConvTile::Subgroup8, true),
        (ConvTile::Subgroup8, false),
        (ConvTile::Register { tp: 8, tc4: 2 }, true),
    ];
    // (b, f, cin, cout, h, w, kt, packed, per-clip bias). The packed ones over a multiple of 4
    // channels and at least 64 pixels (a multiple of 4) take the frame GEMM: one block (32 x 64
    // at 8x8), ragged channel and pixel blocks (70 channels, 9x12 and 8x10 pixels), one and two
    // frames (every tap past an end), kt 1 and 5; the others fall back, 4x4 for too few pixels.
    let cases = [
        (1, 6, 32, 32, 8, 8, 3, true, true),
        (3, 6, 8, 70, 9, 12, 3, true, true),
        (2, 2, 4, 33, 8, 10, 3, true, false),
        (1, 1, 12, 5, 9, 8, 3, true, true),
        (2, 6, 16, 40, 8, 9, 5, true, true),
        (1, 4, 20, 8, 8, 8, 1, true, false),
        (1, 6, 32, 32, 4, 4, 3, true, true),
        (2, 6, 7, 70, 3, 5, 3, false, true),
        (2, 3, 5, 9, 2, 3, 3, true, false),
        (1, 1, 4, 3, 1, 1, 3, false, true),
    ];
    for (tile, frame_gemm) in paths {
        for &(b, f, cin, cout, h, w, kt, packed, per_clip) in &cases {
            let w_torch = HostTensor::random([cout, cin, kt], rng.next_u64(), 1.0);
            let mut op = TemporalConv1d {
                bias_per_clip: per_clip,
                residual: true,
                tile: Some(tile),
                frame_gemm,
                ..TemporalConv1d::new(true)
            };
            let weight = if packed {
                op.weight = WeightLayout::Packed { cout };
                pack_temporal_weight(&w_torch).unwrap()
            } else {
                w_torch
            };
            let bias_shape = if per_clip { vec![b, cout] } else { vec![cout] };
            let inputs = vec![
                HostTensor::random([b, f, cin, h, w], rng.next_u64(), 1.0),
                weight,
                HostTensor::random(bias_shape, rng.next_u64(), 1.0),
                HostTensor::random([b, f, cout, h, w], rng.next_u64(), 1.0),
            ];
            let ctx = format!(
                "temporal {tile:?} gemm {frame_gemm} b{b} f{f} {cin}->{cout} {h}x{w} kt{kt} packed {packed}"
            );
            let descs: Vec<_> = inputs.iter().map(|h| h.desc(DType::F32)).collect();
            let outs = op.infer(&descs).unwrap();
            let plan = op.plan(gpu(), &descs, &outs).unwrap();
            let g = gpu();
            let subgroups = g.supports_subgroups()
                && g.info.subgroup_min_size == 8
                && g.info.subgroup_max_size == 8;
            let want_gemm = subgroups
                && tile == ConvTile::Subgroup8
                && frame_gemm
                && packed
                && cin % 4 == 0
                && (h * w) % 4 == 0
                && h * w >= 64;
            assert_eq!(
                plan.dispatches[0].entry == "temporal_mm",
                want_gemm,
                "{ctx}: planned {}",
                plan.dispatches[0].entry
            );
            for dtype in dtypes() {
                let (atol, rtol) = tol(dtype, cin * kt);
                check_op(op, &inputs, dtype, atol, rtol, &format!("{ctx} {dtype:?}"));
            }
        }
    }
    // The packed temporal weight equals the packed [Cout, Cin, kt, 1] conv weight.
    let w = HostTensor::random([5, 3, 3], 3, 1.0);
    let p = pack_temporal_weight(&w).unwrap();
    assert_eq!(p.shape, vec![3, 3, 1, 8]);
    assert_eq!(p.data[(2 * 3 + 1) * 8 + 4], w.data[(4 * 3 + 2) * 3 + 1]);
    assert!(pack_temporal_weight(&HostTensor::zeros([5, 3])).is_err());
}

#[test]
fn temporal_frame_gemm_splits_clips_over_the_binding_limit() {
    use ardup_gpu::ops::conv::pack_temporal_weight;
    let mut rng = Rng::new(19);
    let (b, f, c, cout, h, w) = (3, 4, 8, 12, 8, 8);
    let per_clip = (f * c.max(cout) * h * w * 4) as u64;
    let op = TemporalConv1d {
        bias_per_clip: true,
        residual: true,
        weight: WeightLayout::Packed { cout },
        tile: Some(ConvTile::Subgroup8),
        max_binding_bytes: Some(per_clip + 256),
        ..TemporalConv1d::new(true)
    };
    let inputs = vec![
        HostTensor::random([b, f, c, h, w], rng.next_u64(), 1.0),
        pack_temporal_weight(&HostTensor::random([cout, c, 3], rng.next_u64(), 1.0)).unwrap(),
        HostTensor::random([b, cout], rng.next_u64(), 1.0),
        HostTensor::random([b, f, cout, h, w], rng.next_u64(), 1.0),
    ];
    let descs: Vec<_> = inputs.iter().map(|h| h.desc(DType::F32)).collect();
    let outs = op.infer(&descs).unwrap();
    let plan = op.plan(gpu(), &descs, &outs).unwrap();
    assert_eq!(plan.dispatches.len(), 3, "one dispatch per clip");
    let g = gpu();
    if g.supports_subgroups() && g.info.subgroup_min_size == 8 && g.info.subgroup_max_size == 8 {
        assert!(plan.dispatches.iter().all(|d| d.entry == "temporal_mm"));
    }
    let (atol, rtol) = tol(DType::F32, c * 3);
    check_op(
        op,
        &inputs,
        DType::F32,
        atol,
        rtol,
        "temporal frame GEMM split",
    );
}

#[test]
fn temporal_conv_splits_clips_and_rejects_bad_shapes() {
    let mut rng = Rng::new(15);
    let (b, f, c, h, w) = (3, 4, 3, 3, 5);
    let per_clip = (f * c * h * w * 4) as u64;
    let op = TemporalConv1d {
        max_binding_bytes: Some(per_clip + 256),
        ..TemporalConv1d::new(true)
    };
    let inputs = vec![
        HostTensor::random([b, f, c, h, w], rng.next_u64(), 1.0),
        HostTensor::random([c, c, 3], rng.next_u64(), 1.0),
        HostTensor::random([c], rng.next_u64(), 1.0),
    ];
    let descs: Vec<_> = inputs.iter().map(|h| h.desc(DType::F32)).collect();
    let outs = op.infer(&descs).unwrap();
    assert_eq!(op.plan(gpu(), &descs, &outs).unwrap().dispatches.len(), 3);
    let (atol, rtol) = tol(DType::F32, c * 3);
    check_op(op, &inputs, DType::F32, atol, rtol, "temporal split");
    for tile in [ConvTile::Subgroup8, ConvTile::Register { tp: 8, tc4: 2 }] {
        let fused = TemporalConv1d {
            bias_per_clip: true,
            residual: true,
            tile: Some(tile),
            ..op
        };
        let fused_inputs = vec![
            inputs[0].clone(),
            inputs[1].clone(),
            HostTensor::random([b, c], rng.next_u64(), 1.0),
            HostTensor::random([b, f, c, h, w], rng.next_u64(), 1.0),
        ];
        let descs: Vec<_> = fused_inputs.iter().map(|h| h.desc(DType::F32)).collect();
        let outs = fused.infer(&descs).unwrap();
        assert_eq!(
            fused.plan(gpu(), &descs, &outs).unwrap().dispatches.len(),
            3
        );
        let ctx = format!("temporal split, per-clip bias + residual, {tile:?}");
        check_op(fused, &fused_inputs, DType::F32, atol, rtol, &ctx);
    }

    let e = op
        .infer(&[
            descs[0].clone(),
            TensorDesc::f32([c, c + 1, 3]),
            descs[2].clone(),
        ])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("temporal_conv1d") && e.contains("[3, 4, 3]"),
        "{e}"
    );
    let e = op
        .infer(&[
            TensorDesc::f32([f, c, h, w]),
            descs[1].clone(),
            descs[2].clone(),
        ])
        .unwrap_err()
        .to_string();
    assert!(e.contains("[B, F, C, H, W]"), "{e}");
}

/// The entry the plan picks on `g` for a 3x3 conv of [1, 8, 6, 6] to 16 channels.
fn planned_entry(g: &ardup_gpu::gpu::Gpu, op: Conv2d) -> &'static str {
    planned_entry_for(g, op, 16)
}

fn planned_entry_for(g: &ardup_gpu::gpu::Gpu, op: Conv2d, cout: usize) -> &'static str {
    let descs = vec![
        TensorDesc::f32(vec![1, 8, 6, 6]),
        TensorDesc::f32(vec![cout, 8, 3, 3]),
    ];
    let out = op.infer(&descs).unwrap();
    op.plan(g, &descs, &out).unwrap().dispatches[0].entry
}

#[test]
fn conv2d_subgroup_entry_needs_8_lane_subgroups() {
    use ardup_gpu::gpu::{AdapterClass, Gpu, GpuOptions};
    let g = gpu();
    let eight =
        g.supports_subgroups() && g.info.subgroup_min_size == 8 && g.info.subgroup_max_size == 8;
    let mut forced = Conv2d::new(1, Padding::Pad(1));
    forced.tile = Some(ConvTile::Subgroup8);
    // 16 output channels fit the 32-channel block; 64 and 128 the 64-channel one, 96 the
    // 32-channel one again (no idle channels against 32).
    let sg_or_reg = if eight { "conv_sg8_c32" } else { "conv_reg" };
    assert_eq!(planned_entry(g, forced), sg_or_reg);
    if eight {
        for (cout, entry) in [(64, "conv_sg8"), (128, "conv_sg8"), (96, "conv_sg8_c32")] {
            assert_eq!(planned_entry_for(g, forced, cout), entry, "cout {cout}");
        }
    }
    if g.class == AdapterClass::Lavapipe {
        assert_eq!(planned_entry(g, Conv2d::new(1, Padding::Pad(1))), sg_or_reg);
    }
    // ARDUP_NO_SUBGROUPS: conv_sg.wgsl would not compile there; the forced tile runs conv_reg.
    let options = GpuOptions {
        no_subgroups: true,
        ..GpuOptions::from_env()
    };
    let plain = Gpu::new(&options).expect("a wgpu adapter");
    assert_eq!(planned_entry(&plain, forced), "conv_reg");
}

// Winograd F(4x4, 3x3): the transforms' coefficients (up to 5 on the input side and 8 on the
// output side) scale the f32 rounding of the 36-term products, measured at about 20x a direct
// conv's error (src/ops/conv/winograd.rs), hence 20x the direct tolerance's absolute term.
fn wino_tol(dtype: DType, k: usize) -> (f32, f32) {
    let (atol, rtol) = tol(dtype, k);
    (20.0 * atol, rtol)
}

#[test]
fn conv2d_winograd_matches_cpu_on_odd_shapes_and_every_epilogue() {
    let mut rng = Rng::new(23);
    let silu = UnaryKind::Silu;
    let affine = UnaryKind::Affine {
        alpha: -0.5,
        beta: 0.25,
    };
    // (n, c1, c2, cout, h, w, pad, act, bias, residual, packed): ragged tiles (h, w not
    // multiples of 4, down to 1x1), pad 0 and 1, a concat, Cout off the GEMM's 32-row block.
    let cases = [
        (
            1,
            4,
            0,
            5,
            7,
            9,
            1,
            UnaryKind::Identity,
            false,
            false,
            false,
        ),
        (2, 8, 0, 3, 1, 1, 1, silu, true, false, true),
        (1, 4, 8, 33, 5, 6, 1, affine, true, true, true),
        (3, 12, 0, 7, 6, 6, 0, silu, false, true, false),
        (1, 16, 0, 64, 8, 8, 1, UnaryKind::Identity, true, true, true),
        (2, 4, 4, 2, 9, 3, 1, silu, true, true, false),
    ];
    for dtype in dtypes() {
        for &(n, c1, c2, cout, h, w, pad, act, bias, residual, packed) in &cases {
            let mut op = Conv2d::new(1, Padding::Pad(pad));
            (op.concat, op.bias, op.residual, op.act) = (c2 > 0, bias, residual, act);
            op.tile = Some(ConvTile::Winograd);
            if packed {
                op.weight = WeightLayout::Packed { cout };
            }
            let c = Case {
                n,
                c1,
                c2,
                cout,
                h,
                w,
                k: 3,
            };
            let inputs = conv_inputs(&op, &c, &mut rng);
            let (atol, rtol) = wino_tol(dtype, (c1 + c2) * 9);
            let ctx = format!("winograd n{n} c{c1}+{c2} -> {cout} {h}x{w} pad {pad} {act:?}");
            check_op(op, &inputs, dtype, atol, rtol, &ctx);
        }
    }
}

#[test]
fn conv2d_winograd_chunks_and_per_clip_bias_match_cpu() {
    let mut rng = Rng::new(29);
    // 6 images of 10x11 (3 x 3 tiles each, 54 tiles); 8 channels in, 4 out. A binding limit just
    // over the largest tensor leaves room for 4-20 tiles of V per chunk: several chunks, the
    // last one short.
    let (n, cin, cout, h, w) = (6, 8, 4, 10, 11);
    let x_bytes = (n * cin * h * w * 4) as u64;
    for limit in [
        None,
        Some(x_bytes + 256),
        Some(x_bytes.max(36 * 4 * 8 * 4 * 3)),
    ] {
        let mut op = Conv2d::new(1, Padding::Pad(1));
        (op.bias, op.bias_frames, op.tile) = (true, 3, Some(ConvTile::Winograd));
        op.max_binding_bytes = limit;
        let inputs = vec![
            HostTensor::random([n, cin, h, w], rng.next_u64(), 1.0),
            HostTensor::random([cout, cin, 3, 3], rng.next_u64(), 1.0),
            HostTensor::random([2, cout], rng.next_u64(), 1.0),
        ];
        let (atol, rtol) = wino_tol(DType::F32, cin * 9);
        let ctx = format!("winograd per-clip bias, binding limit {limit:?}");
        check_op(op, &inputs, DType::F32, atol, rtol, &ctx);
    }
}

#[test]
fn conv2d_winograd_agrees_with_its_cpu_reference_and_falls_back_where_it_cannot_run() {
    use ardup_gpu::ops::conv::winograd;
    let g = gpu();
    // The kernels' error against a direct conv is the algorithm's: within a small factor of the
    // f32 reference's (they sum the channels in another order), where a wrong coefficient or a
    // misplaced tile would be off by the outputs' own size.
    let x = HostTensor::random([2, 32, 9, 13], 5, 1.0);
    let w = HostTensor::random([40, 32, 3, 3], 6, 1.0);
    let mut op = Conv2d::new(1, Padding::Pad(1));
    let direct = op.cpu(&[&x, &w]).unwrap().remove(0);
    let reference = winograd::reference(&x, &w, 1);
    op.tile = Some(ConvTile::Winograd);
    let xs = Tensor::upload(g, &x, DType::F32).unwrap();
    let ws = Tensor::upload(g, &w, DType::F32).unwrap();
    let got = run_op(g, op, &[&xs, &ws]).unwrap()[0].download(g).unwrap();
    let max_diff = |a: &HostTensor| {
        a.data
            .iter()
            .zip(&direct.data)
            .fold(0.0f32, |m, (p, q)| m.max((p - q).abs()))
    };
    let scale = direct.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let (gpu_err, ref_err) = (max_diff(&got), max_diff(&reference));
    assert!(
        gpu_err <= 3.0 * ref_err + 1e-6 * scale,
        "kernels {gpu_err:e} vs reference {ref_err:e} off a direct conv (outputs up to {scale})"
    );
    // Stride 2, a 1x1 kernel and 3 input channels (no vec4 GEMM) run a direct kernel instead.
    for (stride, k, cin) in [(2, 3, 8), (1, 1, 8), (1, 3, 3)] {
        let mut op = Conv2d::new(stride, Padding::Pad(k / 2));
        op.tile = Some(ConvTile::Winograd);
        let inputs = vec![
            HostTensor::random([1, cin, 7, 6], 7, 1.0),
            HostTensor::random([5, cin, k, k], 8, 1.0),
        ];
        let (atol, rtol) = tol(DType::F32, cin * k * k);
        let ctx = format!("forced winograd falls back: stride {stride} k {k} cin {cin}");
        check_op(op, &inputs, DType::F32, atol, rtol, &ctx);
    }
}

/// The adapter's table picks a conv's kernel from one image's shape, so an image's output is
/// bit-identical alone and inside a batch (lavapipe runs these 16x16 layers by Winograd, whose
/// rounding differs from the direct kernel's).
#[test]
fn conv2d_image_result_does_not_depend_on_its_batch() {
    let g = gpu();
    let (cin, cout, hw) = (16, 32, 16);
    let batch = HostTensor::random([3, cin, hw, hw], 41, 1.0);
    let first = HostTensor::new([1, cin, hw, hw], batch.data[..cin * hw * hw].to_vec()).unwrap();
    let w = HostTensor::random([cout, cin, 3, 3], 42, 1.0);
    let ws = Tensor::upload(g, &w, DType::F32).unwrap();
    let run = |x: &HostTensor| {
        let xs = Tensor::upload(g, x, DType::F32).unwrap();
        let op = Conv2d::new(1, Padding::Pad(1));
        run_op(g, op, &[&xs, &ws]).unwrap()[0].download(g).unwrap()
    };
    let alone = run(&first);
    let in_batch = run(&batch);
    assert_eq!(alone.data[..], in_batch.data[..alone.data.len()]);
}

/// `--no-winograd` / ARDUP_NO_WINOGRAD keeps the table's convs direct (one dispatch, nothing
/// persistent), where lavapipe's table would otherwise take Winograd for this layer.
#[test]
fn no_winograd_keeps_convs_on_the_direct_kernel() {
    use ardup_gpu::gpu::{AdapterClass, Gpu, GpuOptions};
    use ardup_gpu::graph::Graph;
    let build = |g: &Gpu| {
        let mut gr = Graph::new();
        let x = gr.input("x", TensorDesc::f32([1, 16, 16, 16]));
        let w = HostTensor::random([32, 16, 3, 3], 3, 1.0);
        let w = gr.constant("w", Tensor::upload(g, &w, DType::F32).unwrap());
        let y = gr
            .op("conv", Conv2d::new(1, Padding::Pad(1)), &[x, w])
            .unwrap();
        gr.output("y", y);
        gr.compile(g).unwrap()
    };
    let off = Gpu::new(&GpuOptions {
        no_winograd: true,
        ..GpuOptions::from_env()
    })
    .expect("a wgpu adapter");
    let exec = build(&off);
    assert_eq!(exec.dispatch_count(), 1);
    assert_eq!(exec.memory().persistent_bytes, 0);
    if gpu().class == AdapterClass::Lavapipe && !gpu().no_winograd {
        assert_eq!(build(gpu()).dispatch_count(), 3, "input, GEMM, output");
    }
}
