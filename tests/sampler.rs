mod common;

use ardup_gpu::graph::{run_op, Graph};
use ardup_gpu::ops::random::{stream_normals, RandomNormal};
use ardup_gpu::ops::sampler::{CfgMix, DdimStep, DdpmStep, Objective, Variance};
use ardup_gpu::ops::{self, Op};
use ardup_gpu::tensor::{DType, HostTensor, Tensor};
use common::{assert_close, check_op, dtypes, gpu, Rng};

// GPU vs CPU reference. f32: the GPU uses coefficients precomputed in f64 and rounded once,
// the CPU computes them in f32, and x0 = (x - s m) / a amplifies that by up to 1/a ~ 4.5 for
// alpha_bar >= 0.05, so a few ulp of |values| <~ 20. f16: inputs are rounded identically on both
// sides, so only the f16 rounding of the output remains (relative 2^-11).
fn tol(dtype: DType) -> (f32, f32) {
    match dtype {
        DType::F16 => (2e-3, 1e-3),
        _ => (2e-5, 2e-5),
    }
}

fn odd_shape(rng: &mut Rng) -> Vec<usize> {
    match rng.range(0, 3) {
        0 => vec![1],
        1 => vec![rng.range(1, 3), 1, rng.range(1, 9), rng.range(1, 13)],
        2 => vec![rng.range(1, 2), 4, rng.range(5, 20), rng.range(5, 20)],
        _ => vec![rng.range(100, 3000)],
    }
}

fn rand(shape: &[usize], rng: &mut Rng, scale: f32) -> HostTensor {
    HostTensor::random(shape.to_vec(), rng.next_u64(), scale)
}

fn run1(op: impl Op + 'static, inputs: &[&HostTensor]) -> Vec<HostTensor> {
    let g = gpu();
    let t: Vec<Tensor> = inputs
        .iter()
        .map(|h| Tensor::upload(g, h, DType::F32).unwrap())
        .collect();
    let refs: Vec<&Tensor> = t.iter().collect();
    run_op(g, op, &refs)
        .unwrap()
        .iter()
        .map(|o| o.download(g).unwrap())
        .collect()
}

fn zip_map(a: &HostTensor, b: &HostTensor, f: impl Fn(f32, f32) -> f32) -> HostTensor {
    let data = a.data.iter().zip(&b.data).map(|(&x, &y)| f(x, y)).collect();
    HostTensor::new(a.shape.clone(), data).unwrap()
}

#[test]
fn cfg_mix_matches_cpu_and_its_endpoints() {
    let mut rng = Rng::new(3);
    for dtype in dtypes() {
        for w in [0.0, 1.0, 7.5, -0.5] {
            let shape = odd_shape(&mut rng);
            let (c, u) = (rand(&shape, &mut rng, 2.0), rand(&shape, &mut rng, 2.0));
            let (atol, rtol) = tol(dtype);
            check_op(
                CfgMix { guidance: w },
                &[c, u],
                dtype,
                atol,
                rtol,
                &format!("w={w} {shape:?}"),
            );
        }
    }
    let shape = [3, 7, 5];
    let (c, u) = (rand(&shape, &mut rng, 2.0), rand(&shape, &mut rng, 2.0));
    // w = 1: u + (c - u) equals c up to one rounding of c - u (half an ulp of 4 = 2.4e-7).
    let got = &run1(CfgMix { guidance: 1.0 }, &[&c, &u])[0];
    assert_close(got, &c, 5e-7, 0.0, "w=1 gives cond");
    // w = 0: exactly uncond.
    let got = &run1(CfgMix { guidance: 0.0 }, &[&c, &u])[0];
    assert_eq!(got.data, u.data, "w=0 gives uncond");
}

#[test]
fn ddim_matches_cpu_in_every_configuration() {
    let mut rng = Rng::new(5);
    for dtype in dtypes() {
        for cfg in 0..32u32 {
            let bit = |k: u32| cfg & (1 << k) != 0;
            let ab_t = 0.05 + 0.9 * (rng.range(0, 1000) as f32 / 1000.0);
            let ab_prev = (ab_t + 0.04).min(0.999);
            let op = DdimStep {
                alpha_bar_t: ab_t,
                alpha_bar_prev: ab_prev,
                eta_sigma: if bit(0) {
                    0.5 * (1.0 - ab_prev).sqrt()
                } else {
                    0.0
                },
                objective: if bit(1) { Objective::V } else { Objective::Eps },
                clip_x0: bit(2).then_some(1.0),
                guidance: bit(3).then_some(3.0),
                write_x0: bit(4),
            };
            let shape = odd_shape(&mut rng);
            let mut inputs = vec![rand(&shape, &mut rng, 2.0), rand(&shape, &mut rng, 1.5)];
            if op.guidance.is_some() {
                inputs.push(rand(&shape, &mut rng, 1.5));
            }
            if op.eta_sigma > 0.0 {
                inputs.push(rand(&shape, &mut rng, 2.0));
            }
            let (atol, rtol) = tol(dtype);
            check_op(op, &inputs, dtype, atol, rtol, &format!("{op:?} {shape:?}"));
        }
    }
}

#[test]
fn ddpm_matches_cpu_in_every_configuration() {
    let mut rng = Rng::new(7);
    for dtype in dtypes() {
        for cfg in 0..32u32 {
            let bit = |k: u32| cfg & (1 << k) != 0;
            let ab_t = 0.05 + 0.9 * (rng.range(0, 1000) as f32 / 1000.0);
            let last = bit(0);
            let (ab_prev, beta) = if last {
                (1.0, 1.0 - ab_t)
            } else {
                let beta = 0.02;
                (ab_t / (1.0 - beta), beta)
            };
            let op = DdpmStep {
                alpha_bar_t: ab_t,
                alpha_bar_prev: ab_prev.min(1.0),
                beta_t: beta,
                objective: if bit(1) { Objective::V } else { Objective::Eps },
                clip_x0: bit(2).then_some(1.0),
                variance: if bit(3) {
                    Variance::FixedLarge
                } else {
                    Variance::FixedSmall
                },
                guidance: bit(4).then_some(2.0),
                write_x0: cfg % 3 == 0,
            };
            let shape = odd_shape(&mut rng);
            let mut inputs = vec![rand(&shape, &mut rng, 2.0), rand(&shape, &mut rng, 1.5)];
            if op.guidance.is_some() {
                inputs.push(rand(&shape, &mut rng, 1.5));
            }
            if op.variance_value() > 0.0 {
                inputs.push(rand(&shape, &mut rng, 2.0));
            }
            let (atol, rtol) = tol(dtype);
            check_op(op, &inputs, dtype, atol, rtol, &format!("{op:?} {shape:?}"));
        }
    }
}

/// A known x0 and eps, and x_t = sqrt(ab) x0 + sqrt(1 - ab) eps.
struct Truth {
    x0: HostTensor,
    eps: HostTensor,
    xt: HostTensor,
    v: HostTensor,
}

fn truth(shape: &[usize], ab: f32, x0_scale: f32, rng: &mut Rng) -> Truth {
    let x0 = rand(shape, rng, x0_scale);
    let eps = rand(shape, rng, 2.0);
    let (a, s) = (ab.sqrt(), (1.0 - ab).sqrt());
    let xt = zip_map(&x0, &eps, |x, e| a * x + s * e);
    let v = zip_map(&x0, &eps, |x, e| a * e - s * x);
    Truth { x0, eps, xt, v }
}

fn ddim(ab_t: f32, ab_prev: f32, objective: Objective, clip: Option<f32>) -> DdimStep {
    DdimStep {
        alpha_bar_t: ab_t,
        alpha_bar_prev: ab_prev,
        eta_sigma: 0.0,
        objective,
        clip_x0: clip,
        guidance: None,
        write_x0: true,
    }
}

#[test]
fn ddim_with_the_true_eps_or_v_lands_on_the_known_trajectory() {
    let mut rng = Rng::new(9);
    let (ab_t, ab_prev) = (0.3f32, 0.55f32);
    let shape = [2, 4, 9, 7];
    let t = truth(&shape, ab_t, 1.0, &mut rng);
    let want = zip_map(&t.x0, &t.eps, |x, e| {
        ab_prev.sqrt() * x + (1.0 - ab_prev).sqrt() * e
    });
    // Only f32 rounding of x_t and of the recovery (x_t - s eps) / a: a few ulp of |x| <= 4.
    for (objective, model) in [(Objective::Eps, &t.eps), (Objective::V, &t.v)] {
        let out = run1(ddim(ab_t, ab_prev, objective, None), &[&t.xt, model]);
        assert_close(&out[1], &t.x0, 3e-6, 0.0, &format!("{objective:?} x0"));
        assert_close(&out[0], &want, 3e-6, 0.0, &format!("{objective:?} x_prev"));
    }
}

#[test]
fn ddim_clipping_clamps_x0_and_stays_consistent() {
    let mut rng = Rng::new(10);
    let (ab_t, ab_prev) = (0.4f32, 0.6f32);
    let shape = [5, 3, 11];
    let t = truth(&shape, ab_t, 3.0, &mut rng);
    assert!(
        t.x0.data.iter().any(|v| v.abs() > 1.0),
        "data must exceed the clip"
    );
    let out = run1(
        ddim(ab_t, ab_prev, Objective::Eps, Some(1.0)),
        &[&t.xt, &t.eps],
    );
    let clamped = HostTensor::new(
        shape,
        t.x0.data.iter().map(|v| v.clamp(-1.0, 1.0)).collect(),
    )
    .unwrap();
    assert!(
        out[1].data.iter().all(|v| v.abs() <= 1.0),
        "x0 exceeds the clip"
    );
    assert_close(&out[1], &clamped, 3e-6, 0.0, "clamped x0");
    // eps is recomputed from the clamped x0, so x_prev follows the clamped prediction.
    let (a, s) = (ab_t.sqrt(), (1.0 - ab_t).sqrt());
    let want = zip_map(&t.xt, &clamped, |x, c| {
        let eps = (x - a * c) / s;
        ab_prev.sqrt() * c + (1.0 - ab_prev).sqrt() * eps
    });
    assert_close(&out[0], &want, 1e-5, 0.0, "x_prev from the clamped x0");
}

#[test]
fn ddpm_gives_the_posterior_mean_and_its_variance() {
    let mut rng = Rng::new(12);
    let shape = [3, 4, 5, 3];
    let beta = 0.03f32;
    let (ab_prev, ab_t) = (0.5f32, 0.5 * (1.0 - 0.03));
    let t = truth(&shape, ab_t, 1.0, &mut rng);
    let op = |variance| DdpmStep {
        alpha_bar_t: ab_t,
        alpha_bar_prev: ab_prev,
        beta_t: beta,
        objective: Objective::Eps,
        clip_x0: None,
        variance,
        guidance: None,
        write_x0: false,
    };
    // Closed-form posterior mean in f64 (Ho et al. eq. 7), independent of the op's coefficients.
    let (abt, abp, b) = (ab_t as f64, ab_prev as f64, beta as f64);
    let mean = zip_map(&t.x0, &t.xt, |x0, xt| {
        let c1 = abp.sqrt() * b / (1.0 - abt);
        let c2 = (1.0 - b).sqrt() * (1.0 - abp) / (1.0 - abt);
        (c1 * x0 as f64 + c2 * xt as f64) as f32
    });
    let zero = HostTensor::zeros(shape);
    let z = rand(&shape, &mut rng, 2.0);
    for (variance, var) in [
        (Variance::FixedSmall, b * (1.0 - abp) / (1.0 - abt)),
        (Variance::FixedLarge, b),
    ] {
        let m = &run1(op(variance), &[&t.xt, &t.eps, &zero])[0];
        assert_close(m, &mean, 5e-6, 0.0, &format!("{variance:?} mean"));
        let noisy = &run1(op(variance), &[&t.xt, &t.eps, &z])[0];
        let want = zip_map(&mean, &z, |m, z| m + var.sqrt() as f32 * z);
        assert_close(
            noisy,
            &want,
            1e-5,
            0.0,
            &format!("{variance:?} noise scale"),
        );
    }
}

#[test]
fn ddpm_at_t0_returns_the_posterior_mean_without_noise() {
    let mut rng = Rng::new(13);
    let shape = [2, 4, 3, 5];
    let beta = 0.01f32;
    let ab_t = 1.0 - beta;
    let t = truth(&shape, ab_t, 1.0, &mut rng);
    for variance in [Variance::FixedSmall, Variance::FixedLarge] {
        let op = DdpmStep {
            alpha_bar_t: ab_t,
            alpha_bar_prev: 1.0,
            beta_t: beta,
            objective: Objective::V,
            clip_x0: None,
            variance,
            guidance: None,
            write_x0: false,
        };
        assert_eq!(op.variance_value(), 0.0);
        // At t = 0 the posterior mean is x0 itself (coef1 = 1, coef2 = 0). Recovering x0 through
        // v with a = 0.995, s = 0.1 costs a few ulp.
        let out = &run1(op, &[&t.xt, &t.v])[0];
        assert_close(out, &t.x0, 3e-6, 0.0, &format!("{variance:?}"));
    }
}

#[test]
fn ddim_step_fed_by_gpu_noise_matches_cpu_stream() {
    let g = gpu();
    let mut rng = Rng::new(14);
    let shape = vec![1, 4, 7, 9];
    let (seed, offset) = (99, 3);
    let op = DdimStep {
        alpha_bar_t: 0.2,
        alpha_bar_prev: 0.3,
        eta_sigma: 0.4,
        objective: Objective::Eps,
        clip_x0: None,
        guidance: Some(5.0),
        write_x0: false,
    };
    let (x, c, u) = (
        rand(&shape, &mut rng, 1.0),
        rand(&shape, &mut rng, 1.0),
        rand(&shape, &mut rng, 1.0),
    );
    let mut graph = Graph::new();
    let ids: Vec<_> = [&x, &c, &u]
        .iter()
        .enumerate()
        .map(|(i, h)| graph.constant(&format!("in{i}"), Tensor::upload(g, h, DType::F32).unwrap()))
        .collect();
    let noise = graph
        .op(
            "noise",
            RandomNormal::new(shape.clone(), DType::F32, seed, offset),
            &[],
        )
        .unwrap();
    let y = graph
        .op("ddim", op, &[ids[0], ids[1], ids[2], noise])
        .unwrap();
    graph.output("y", y);
    let exec = graph.compile(g).unwrap();
    exec.run(g).unwrap();
    let got = exec.output("y").unwrap().download(g).unwrap();
    let z = HostTensor::new(shape.clone(), stream_normals(seed, offset, 0, x.numel())).unwrap();
    let want = &ops::run_cpu(&op, &[&x, &c, &u, &z]).unwrap()[0];
    // Noise differs by <= 3e-5 (see tests/random.rs) times sigma, plus the step's own rounding.
    assert_close(&got, want, 3e-5, 2e-5, "ddim with in-graph noise");
}

fn expect_err(op: impl Op + 'static, shapes: &[&[usize]], dtypes: &[DType], needle: &str) {
    let g = gpu();
    let t: Vec<Tensor> = shapes
        .iter()
        .zip(dtypes.iter().cycle())
        .map(|(s, &d)| Tensor::upload(g, &HostTensor::zeros(s.to_vec()), d).unwrap())
        .collect();
    let refs: Vec<&Tensor> = t.iter().collect();
    let err = run_op(g, op, &refs).unwrap_err().to_string();
    assert!(err.contains(needle), "expected `{needle}` in: {err}");
}

#[test]
fn bad_sampler_inputs_give_errors() {
    let f32s = [DType::F32];
    expect_err(
        CfgMix { guidance: 2.0 },
        &[&[2, 3], &[3, 2]],
        &f32s,
        "cfg_mix (node `cfg_mix`): uncond must match cond: expected [2, 3], found [3, 2]",
    );
    let step = DdimStep {
        alpha_bar_t: 0.5,
        alpha_bar_prev: 0.6,
        eta_sigma: 0.2,
        objective: Objective::Eps,
        clip_x0: None,
        guidance: None,
        write_x0: false,
    };
    expect_err(
        step,
        &[&[4], &[4]],
        &f32s,
        "expects 3 inputs (x_t, model_out, noise), got 2",
    );
    expect_err(step, &[&[4], &[4], &[5]], &f32s, "noise must match x_t");
    if common::gpu().supports_f16() {
        expect_err(
            step,
            &[&[4], &[4], &[4]],
            &[DType::F32, DType::F16],
            "one storage dtype",
        );
    }
    let too_noisy = DdimStep {
        eta_sigma: 0.7,
        ..step
    };
    expect_err(too_noisy, &[&[4], &[4], &[4]], &f32s, "sigma^2");
    let bad_ab = DdpmStep {
        alpha_bar_t: 1.0,
        alpha_bar_prev: 1.0,
        beta_t: 0.1,
        objective: Objective::Eps,
        clip_x0: None,
        variance: Variance::FixedSmall,
        guidance: None,
        write_x0: false,
    };
    expect_err(bad_ab, &[&[4], &[4]], &f32s, "alpha_bar_t < 1");
    let bad_clip = DdimStep {
        clip_x0: Some(-1.0),
        eta_sigma: 0.0,
        ..step
    };
    expect_err(bad_clip, &[&[4], &[4]], &f32s, "clip_x0");
}
