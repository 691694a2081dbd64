mod common;

use ardup_gpu::graph::run_op;
use ardup_gpu::ops::elementwise::{Binary, BinaryKind, Unary, UnaryKind};
use ardup_gpu::tensor::{DType, HostTensor};
use common::{check_op, dtypes, Rng};

// f32: only rounding differences between WGSL and Rust libm (exp, erf approximations ~1.5e-7).
// f16 storage: the output is rounded to f16 (relative 2^-11 ~ 4.9e-4) after f32 math.
fn tol(dtype: DType) -> (f32, f32) {
    match dtype {
        DType::F32 => (2e-6, 2e-6),
        DType::F16 => (1e-3, 1e-3),
        DType::U32 => unreachable!("elementwise ops are float-only"),
    }
}

#[test]
fn unary_ops_match_cpu_on_odd_sizes() {
    let kinds = [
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
    let mut rng = Rng::new(1);
    for dtype in dtypes() {
        for kind in kinds {
            let n = rng.range(1, 3000);
            let x = HostTensor::random([n], rng.next_u64(), 6.0);
            let (atol, rtol) = tol(dtype);
            check_op(
                Unary(kind),
                &[x],
                dtype,
                atol,
                rtol,
                &format!("{kind:?} n={n}"),
            );
        }
    }
}

#[test]
fn binary_ops_broadcast_like_numpy() {
    let cases: &[(&[usize], &[usize])] = &[
        (&[7], &[7]),
        (&[3, 5], &[5]),
        (&[2, 1, 4], &[3, 1]),
        (&[1], &[2, 3, 5]),
        (&[2, 6, 1, 1], &[2, 6, 9, 11]),
        (&[2, 1, 3, 1, 5, 1, 1, 2], &[1, 4, 1, 2, 1, 3, 1, 1]),
        // Shapes the host collapses: all size-1, a UNet embedding over [B, F, C, H, W], and a
        // same-shape residual (rank 1 on the GPU, the division-free path).
        (&[1, 1], &[1, 1]),
        (&[1, 1, 12, 1, 1], &[1, 3, 12, 5, 7]),
        (&[2, 3, 17, 5], &[2, 3, 17, 5]),
    ];
    let mut rng = Rng::new(2);
    for dtype in dtypes() {
        for kind in [
            BinaryKind::Add,
            BinaryKind::Sub,
            BinaryKind::Mul,
            BinaryKind::Div,
        ] {
            for (a, b) in cases {
                let ha = HostTensor::random(a.to_vec(), rng.next_u64(), 2.0);
                // Keep divisors away from 0 so the check measures the kernel, not cancellation.
                let mut hb = HostTensor::random(b.to_vec(), rng.next_u64(), 1.0);
                hb.data
                    .iter_mut()
                    .for_each(|v| *v += v.signum() * 0.5 + if *v == 0.0 { 0.5 } else { 0.0 });
                let (atol, rtol) = tol(dtype);
                check_op(
                    Binary(kind),
                    &[ha, hb],
                    dtype,
                    atol,
                    rtol,
                    &format!("{kind:?} {a:?} {b:?}"),
                );
            }
        }
    }
}

#[test]
fn binary_rejects_incompatible_shapes() {
    let g = common::gpu();
    let a = ardup_gpu::tensor::Tensor::upload(g, &HostTensor::zeros([3, 4]), DType::F32).unwrap();
    let b = ardup_gpu::tensor::Tensor::upload(g, &HostTensor::zeros([5]), DType::F32).unwrap();
    let err = run_op(g, Binary(BinaryKind::Add), &[&a, &b]).unwrap_err();
    assert!(
        err.to_string().contains("cannot broadcast [3, 4] with [5]"),
        "{err}"
    );
}
