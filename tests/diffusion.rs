//! Schedules, DDIM spacing and sampler math against the PyTorch reference and a CPU reference;
//! the unrolled UNet DDIM loop against `tests/fixtures/ddim_loop`; seeded determinism.

mod common;
mod fixture;

use ardup_gpu::diffusion::sampler::cpu_step;
use ardup_gpu::diffusion::{
    ddim_timesteps, Denoiser, Method, Noise, Sampler, SamplerConfig, Schedule, ScheduleKind,
    StepPlan, UNetCond, UNetDenoiser, Uncond,
};
use ardup_gpu::graph::{Graph, ValueId};
use ardup_gpu::models::unet::UNet;
use ardup_gpu::models::WeightFile;
use ardup_gpu::ops::sampler::Objective;
use ardup_gpu::tensor::{DType, HostTensor};
use common::Rng;
use fixture::{errors, Fixture};

fn sampler(objective: Objective, method: Method, guidance: f64, clip: Option<f32>) -> Sampler {
    Sampler::new(SamplerConfig {
        schedule: Schedule::new(ScheduleKind::Cosine, 100).unwrap(),
        objective,
        method,
        guidance,
        clip_x0: clip,
    })
    .unwrap()
}

/// Schedules are f64 on both sides; only the order of the cumprod and cos evaluations can
/// differ, so 1e-12 relative.
#[test]
fn schedules_match_reference() {
    let fx = Fixture::open("ddim_step/io.safetensors");
    for (kind, t, name) in [
        (ScheduleKind::Linear, 1000, "linear_1000"),
        (ScheduleKind::Cosine, 100, "cosine_100"),
    ] {
        let s = Schedule::new(kind, t).unwrap();
        for (field, ours) in [
            ("betas", &s.betas),
            ("alphas_cumprod", &s.alphas_cumprod),
            ("posterior_variance", &s.posterior_variance),
            (
                "posterior_log_variance_clipped",
                &s.posterior_log_variance_clipped,
            ),
        ] {
            let want = &fx.f64s[&format!("schedule.{name}.{field}")];
            assert_eq!(ours.len(), want.len());
            for (i, (a, b)) in ours.iter().zip(want).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-12 * b.abs().max(1e-12),
                    "{name}.{field}[{i}]: {a} vs {b}"
                );
            }
        }
    }
}

/// Exact integers: torch's f32 linspace, truncated. Lists from torch 2 (python venv).
#[test]
fn ddim_timesteps_match_torch() {
    let fx = Fixture::open("ddim_step/io.safetensors");
    for (key, t, steps) in [
        ("ddim_timesteps_T100_steps4", 100, 4),
        ("ddim_timesteps_T1000_steps20", 1000, 20),
    ] {
        let want: Vec<(i64, i64)> = serde_json::from_str::<Vec<[i64; 2]>>(&fx.meta[key])
            .unwrap()
            .into_iter()
            .map(|[a, b]| (a, b))
            .collect();
        assert_eq!(ddim_timesteps(t, steps).unwrap(), want, "{key}");
    }
    let lin = |t, s| -> Vec<i64> {
        let p = ddim_timesteps(t, s).unwrap();
        let mut v: Vec<i64> = p.iter().map(|x| x.1).rev().collect();
        v.push(p[0].0);
        v
    };
    assert_eq!(lin(1000, 7), [-1, 141, 284, 427, 570, 713, 856, 999]);
    assert_eq!(
        lin(250, 17),
        [-1, 13, 28, 43, 57, 72, 87, 101, 116, 131, 146, 160, 175, 190, 204, 219, 234, 249]
    );
    let t100_33: Vec<i64> = (0..33).map(|i| -1 + 3 * i).chain([99]).collect();
    assert_eq!(lin(100, 33), t100_33);
    let v = lin(1000, 999);
    assert_eq!(v.iter().sum::<i64>(), 498501);
    assert_eq!(&v[v.len() - 3..], [996, 997, 999]);
    for bad in [0, 101] {
        let e = ddim_timesteps(100, bad).unwrap_err().to_string();
        assert!(e.contains("1..=100"), "{e}");
    }
}

/// (fixture case, method, guidance, clip, t_prev, fixture has x0).
type StepCase = (&'static str, Method, f64, Option<f32>, i64, bool);

/// Runs one step op on the GPU.
fn gpu_step(
    s: &Sampler,
    p: &StepPlan,
    dtype: DType,
    x: &HostTensor,
    cond: &HostTensor,
    uncond: Option<&HostTensor>,
    noise: &HostTensor,
) -> (HostTensor, HostTensor) {
    let gpu = common::gpu();
    let mut g = Graph::new();
    let xv = g.input("x", x.desc(dtype));
    let cv = g.input("c", x.desc(dtype));
    let uv = uncond.map(|_| g.input("u", x.desc(dtype)));
    let nv = g.input("z", x.desc(dtype));
    let (xp, x0) = s.append_step(&mut g, 0, p, xv, cv, uv, Some(nv)).unwrap();
    g.output("xp", xp);
    g.output("x0", x0);
    let exe = g.compile(gpu).unwrap();
    exe.set_input(gpu, "x", x).unwrap();
    exe.set_input(gpu, "c", cond).unwrap();
    if let Some(u) = uncond {
        exe.set_input(gpu, "u", u).unwrap();
    }
    exe.set_input(gpu, "z", noise).unwrap();
    exe.run(gpu).unwrap();
    let get = |n| exe.output(n).unwrap().download(gpu).unwrap();
    (get("xp"), get("x0"))
}

fn plan_at(s: &Sampler, t: i64, t_prev: i64, eta: f64) -> StepPlan {
    let sch = &s.cfg.schedule;
    StepPlan {
        t,
        t_prev,
        alpha_bar: sch.alpha_bar(t),
        alpha_bar_prev: sch.alpha_bar(t_prev),
        sigma: match s.cfg.method {
            Method::Ddim { .. } => sch.ddim_sigma(t, t_prev, eta),
            Method::Ddpm => sch.ddpm_std(t as usize),
        },
        beta: sch.betas[t as usize],
    }
}

/// The fixture's one-step cases, GPU (f32) and the CPU reference. 1e-5 abs (README): the
/// scalars are f64 on the CPU and f32 in the kernel; values are O(1) (x0 up to ~10 for eps at
/// t = 60 where sqrt(ab) is small, so 1e-5 relative to that).
#[test]
fn parity_ddim_step() {
    let fx = Fixture::open("ddim_step/io.safetensors");
    let (x, m, mu, z) = (
        fx.get("input.x_t"),
        fx.get("input.model_out"),
        fx.get("input.model_out_uncond"),
        fx.get("input.noise"),
    );
    let w: f64 = fx.meta["guidance"].parse().unwrap();
    let mut worst = (0.0f32, 0.0f32);
    for (obj, oname) in [(Objective::Eps, "eps"), (Objective::V, "v")] {
        let cases: Vec<StepCase> = vec![
            (
                "eta0",
                Method::Ddim { eta: 0.0, steps: 4 },
                0.0,
                None,
                40,
                true,
            ),
            (
                "eta0.5",
                Method::Ddim { eta: 0.5, steps: 4 },
                0.0,
                None,
                40,
                true,
            ),
            (
                "cfg",
                Method::Ddim { eta: 0.0, steps: 4 },
                w,
                None,
                40,
                true,
            ),
            (
                "final",
                Method::Ddim { eta: 0.0, steps: 4 },
                0.0,
                None,
                -1,
                false,
            ),
        ];
        let mut all = cases;
        all.push(("ddpm", Method::Ddpm, 0.0, Some(1.0), 59, true));
        for (case, method, guidance, clip, t_prev, has_x0) in all {
            let s = sampler(obj, method, guidance, clip);
            let eta = match method {
                Method::Ddim { eta, .. } => eta,
                Method::Ddpm => 0.0,
            };
            let p = plan_at(&s, 60, t_prev, eta);
            let un = (guidance > 0.0).then_some(&mu);
            let prefix = if case == "ddpm" {
                format!("ddpm.{oname}")
            } else {
                format!("ddim.{oname}.{case}")
            };
            let (gx, g0) = gpu_step(&s, &p, DType::F32, &x, &m, un, &z);
            let (cx, c0) = cpu_step(&s.cfg, &p, &x, &m, un, Some(&z));
            let want = fx.get(&format!("{prefix}.x_prev"));
            for (what, got) in [("gpu", &gx), ("cpu", &cx)] {
                let (abs, rel) = errors(got, &want);
                worst = (worst.0.max(abs), worst.1.max(rel));
                assert!(abs <= 1e-5, "{prefix} x_prev ({what}): max abs {abs}");
            }
            if has_x0 {
                let want0 = fx.get(&format!("{prefix}.x0"));
                for (what, got) in [("gpu", &g0), ("cpu", &c0)] {
                    let (abs, _) = errors(got, &want0);
                    let peak = want0.data.iter().fold(1.0f32, |a, v| a.max(v.abs()));
                    assert!(abs <= 1e-5 * peak, "{prefix} x0 ({what}): max abs {abs}");
                }
            }
        }
    }
    eprintln!(
        "parity_ddim_step: max abs {:.3e}, max rel {:.3e}",
        worst.0, worst.1
    );
}

/// GPU step kernels vs the f64 CPU reference on random inputs over the option space.
/// f32: 2e-5 abs + 2e-5 rel (f32 coefficients vs f64). f16 storage: inputs are rounded the same
/// on both sides; the outputs' own rounding is 2^-11 relative, plus intermediate f32 error.
#[test]
fn sampler_math_matches_cpu_reference() {
    let mut rng = Rng::new(5);
    for case in 0..10 {
        let obj = if case % 2 == 0 {
            Objective::V
        } else {
            Objective::Eps
        };
        let method = if case % 3 == 2 {
            Method::Ddpm
        } else {
            Method::Ddim {
                eta: [0.0, 0.3, 1.0][case % 3],
                steps: 10,
            }
        };
        // Guidance on for half the cases, crossing both objectives.
        let guidance = [0.0, 1.5][(case % 2) ^ (case / 5)];
        let clip = (case % 4 == 1).then_some(1.0);
        let s = sampler(obj, method, guidance, clip);
        let plans = s.plan();
        let p = plans[rng.range(0, plans.len() - 1)];
        let shape = [
            rng.range(1, 2),
            1,
            rng.range(1, 5),
            rng.range(1, 7),
            rng.range(1, 9),
        ];
        for dtype in common::dtypes() {
            let r = |seed| HostTensor::random(shape, seed + case as u64 * 10, 1.5).rounded(dtype);
            let (x, c, u, z) = (r(1), r(2), r(3), r(4));
            let un = (guidance > 0.0).then_some(&u);
            let (gx, g0) = gpu_step(&s, &p, dtype, &x, &c, un, &z);
            let (cx, c0) = cpu_step(&s.cfg, &p, &x, &c, un, Some(&z));
            let (atol, rtol) = match dtype {
                DType::F32 => (2e-5, 2e-5),
                _ => (4e-3, 2e-3),
            };
            // x0 from eps divides by sqrt(ab), which is ~0.02 at the noisiest steps.
            let scale = if obj == Objective::Eps {
                1.0 / p.alpha_bar.sqrt() as f32
            } else {
                1.0
            };
            let ctx = format!(
                "case {case} {obj:?} {method:?} w={guidance} clip={clip:?} t={} {shape:?} {}",
                p.t,
                dtype.name()
            );
            common::assert_close(&gx, &cx, atol * scale, rtol, &format!("{ctx} x_prev"));
            common::assert_close(&g0, &c0, atol * scale, rtol, &format!("{ctx} x0"));
        }
    }
}

fn open_unet(dtype: DType) -> UNet {
    let file = WeightFile::open(fixture::path("unet_ar/weights.safetensors")).unwrap();
    UNet::load(common::gpu(), &file, dtype).unwrap()
}

/// The 4-step guided DDIM loop through the psi UNet, with the fixture's noise injected, as one
/// graph.
///
/// Tolerances: the first step runs at t = 99 where sqrt(alpha_bar) = 4.9e-4, and the reference
/// computes x0 = (x_t - sqrt(1-ab) eps) / sqrt(ab) in f32, which amplifies eps's rounding ~2000x:
/// its own step.0.x0 is 9.0e-4 and step.0.x_prev 3.4e-4 away from the same step in f64 (checked
/// below with the f64 CPU reference). The kernel's v-space update (x0 = sqrt(ab) x_t -
/// sqrt(1-ab) v) has no such cancellation. So against the fixture: step.0.x0 within 1.5e-3,
/// x_prev/x0 of every step within 5e-4 (README's 2e-4 plus that inherited 3.4e-4), model outputs
/// within 1e-4 at step 0 (UNet parity) and 2.5e-4 later (their inputs differ by the 3.4e-4).
/// Against the f64 CPU reference on the GPU's own step inputs: 2e-5 for x_prev, 2e-5 / sqrt(ab)
/// for x0.
#[test]
fn parity_plan_ddim_loop() {
    let gpu = common::gpu();
    let fx = Fixture::open("ddim_loop/io.safetensors");
    let unet = open_unet(DType::F32);
    let steps: usize = fx.meta["steps"].parse().unwrap();
    let s = Sampler::new(SamplerConfig {
        schedule: Schedule::from_name(&fx.meta["schedule"], fx.meta["T"].parse().unwrap()).unwrap(),
        objective: Objective::V,
        method: Method::Ddim {
            eta: fx.meta["eta"].parse().unwrap(),
            steps,
        },
        guidance: fx.meta["guidance"].parse().unwrap(),
        clip_x0: None,
    })
    .unwrap();
    let want_pairs: Vec<[i64; 2]> = serde_json::from_str(&fx.meta["timesteps"]).unwrap();
    let pairs: Vec<[i64; 2]> = s.plan().iter().map(|p| [p.t, p.t_prev]).collect();
    assert_eq!(pairs, want_pairs);

    let mut g = Graph::new();
    let x_t = g.input("x_T", fx.get("input.x_T").desc(DType::F32));
    let z_x0 = g.input("z_x0", fx.get("input.z_x0").desc(DType::F32));
    let text = g.input("text_emb", fx.get("input.text_emb").desc(DType::F32));
    let noise: Vec<ValueId> = (0..steps)
        .map(|i| g.input(&format!("noise.{i}"), fx.get("input.x_T").desc(DType::F32)))
        .collect();
    let cond = UNetCond {
        x_cond: Some(z_x0),
        text_emb: Some(text),
        ..Default::default()
    };
    let den = UNetDenoiser::new(gpu, &unet, &mut g, 1, cond, Some(Uncond::Zero)).unwrap();
    let (x0, values) = s
        .build(&mut g, &den, x_t, &Noise::Injected(&noise))
        .unwrap();
    g.output("x0", x0);
    for (i, v) in values.iter().enumerate() {
        g.output(&format!("step.{i}.model_out_cond"), v.model_cond);
        g.output(
            &format!("step.{i}.model_out_uncond"),
            v.model_uncond.unwrap(),
        );
        g.output(&format!("step.{i}.x0"), v.x0);
        g.output(&format!("step.{i}.x_prev"), v.x_prev);
    }
    let exe = g.compile(gpu).unwrap();
    for n in ["x_T", "z_x0", "text_emb"] {
        exe.set_input(gpu, n, &fx.get(&format!("input.{n}")))
            .unwrap();
    }
    for i in 0..steps {
        exe.set_input(
            gpu,
            &format!("noise.{i}"),
            &fx.get(&format!("input.noise.{i}")),
        )
        .unwrap();
    }
    exe.run(gpu).unwrap();
    let mut failures = Vec::new();
    let out = |n: &str| exe.output(n).unwrap().download(gpu).unwrap();
    for (name, _) in exe.outputs() {
        let got = out(&name);
        let key = if name == "x0" {
            "output.x0".to_string()
        } else {
            name.clone()
        };
        let (abs, rel) = errors(&got, &fx.get(&key));
        eprintln!("ddim_loop {key} vs fixture: max abs {abs:.3e}, max rel {rel:.3e}");
        let tol = match key.as_str() {
            "step.0.x0" => 1.5e-3,
            "step.0.model_out_cond" | "step.0.model_out_uncond" => 1e-4,
            k if k.contains("model_out") => 2.5e-4,
            _ => 5e-4,
        };
        if abs > tol {
            failures.push(format!("{key}: max abs {abs} > {tol}"));
        }
    }
    let mut x = fx.get("input.x_T");
    for (i, p) in s.plan().iter().enumerate() {
        let get = |what: &str| out(&format!("step.{i}.{what}"));
        let z = fx.get(&format!("input.noise.{i}"));
        let (cx, c0) = cpu_step(
            &s.cfg,
            p,
            &x,
            &get("model_out_cond"),
            Some(&get("model_out_uncond")),
            Some(&z),
        );
        let (ex, e0) = (errors(&get("x_prev"), &cx).0, errors(&get("x0"), &c0).0);
        eprintln!(
            "ddim_loop step {i} (ab {:.2e}) vs f64 CPU step: x_prev {ex:.3e}, x0 {e0:.3e}",
            p.alpha_bar
        );
        if ex > 2e-5 || e0 > 2e-5 / p.alpha_bar.sqrt() as f32 {
            failures.push(format!("step {i} vs CPU reference: x_prev {ex}, x0 {e0}"));
        }
        x = get("x_prev");
    }
    assert!(failures.is_empty(), "{failures:?}");
}

fn psi_sample(
    unet: &UNet,
    seed: u64,
    dtype: DType,
) -> (HostTensor, ardup_gpu::diffusion::SampleTiming) {
    let gpu = common::gpu();
    let s = sampler(Objective::V, Method::Ddim { eta: 1.0, steps: 3 }, 1.0, None);
    let (b, h) = (2, 8);
    let cond_x = HostTensor::random([b, 4, h, h], 9, 1.0);
    let text = HostTensor::random([b, 24], 10, 1.0);
    s.sample(gpu, &[b, 1, 4, h, h], dtype, seed, |g: &mut Graph| {
        let xc = g.constant(
            "z_x0",
            ardup_gpu::tensor::Tensor::upload(gpu, &cond_x, dtype)?,
        );
        let te = g.constant(
            "text",
            ardup_gpu::tensor::Tensor::upload(gpu, &text, dtype)?,
        );
        let cond = UNetCond {
            x_cond: Some(xc),
            text_emb: Some(te),
            ..Default::default()
        };
        let d = UNetDenoiser::new(gpu, unet, g, b, cond, Some(Uncond::Zero))?;
        Ok(Box::new(d) as Box<dyn Denoiser + '_>)
    })
    .unwrap()
}

/// Same seed: bit-identical samples (one submit each, Philox noise); another seed differs.
#[test]
fn same_seed_gives_identical_samples() {
    let unet = open_unet(DType::F32);
    let (a, _) = psi_sample(&unet, 42, DType::F32);
    // The second graph finds its pipelines cached: its timing is the steady state.
    let (b, timing) = psi_sample(&unet, 42, DType::F32);
    let (c, _) = psi_sample(&unet, 43, DType::F32);
    let bits = |t: &HostTensor| t.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&b), "same seed must give the same bits");
    assert!(a.data.iter().all(|v| v.is_finite()));
    let (diff, _) = a.max_abs_diff(&c);
    assert!(
        diff > 1e-2,
        "another seed must change the sample (max diff {diff})"
    );
    eprintln!(
        "psi 3-step guided DDIM, 2x8x8: {} dispatches in one submit; CPU build {:.1} ms, compile {:.1} ms, record {:.2} ms ({:.3} ms/step), submit {:.1} ms, wait {:.1} ms",
        timing.dispatches, timing.build_ms, timing.compile_ms, timing.encode_ms, timing.cpu_ms_per_step(), timing.submit_ms, timing.gpu_wait_ms
    );
}

#[test]
fn sampler_config_errors() {
    let cfg = |method, guidance| SamplerConfig {
        schedule: Schedule::new(ScheduleKind::Linear, 50).unwrap(),
        objective: Objective::Eps,
        method,
        guidance,
        clip_x0: None,
    };
    for (method, guidance, want) in [
        (Method::Ddim { eta: 0.0, steps: 0 }, 0.0, "1..=50"),
        (
            Method::Ddim {
                eta: 0.0,
                steps: 51,
            },
            0.0,
            "1..=50",
        ),
        (Method::Ddim { eta: 1.5, steps: 5 }, 0.0, "eta"),
        (Method::Ddim { eta: 0.0, steps: 5 }, -1.0, "guidance"),
    ] {
        let e = Sampler::new(cfg(method, guidance))
            .err()
            .expect("must fail")
            .to_string();
        assert!(e.contains(want), "{method:?} w={guidance}: {e}");
    }
    assert!(Schedule::from_name("quadratic", 10)
        .unwrap_err()
        .to_string()
        .contains("quadratic"));
    // A guided step without an unconditional output, and a noisy step without noise.
    let s = Sampler::new(cfg(Method::Ddim { eta: 1.0, steps: 5 }, 2.0)).unwrap();
    let p = s.plan()[0];
    let mut g = Graph::new();
    let x = g.input("x", ardup_gpu::tensor::TensorDesc::f32([4]));
    let e = s
        .append_step(&mut g, 0, &p, x, x, None, Some(x))
        .unwrap_err()
        .to_string();
    assert!(e.contains("unconditional"), "{e}");
    let e = s
        .append_step(&mut g, 0, &p, x, x, Some(x), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("noise"), "{e}");
    // DDPM runs every timestep, the last one without noise.
    let d = Sampler::new(cfg(Method::Ddpm, 0.0)).unwrap().plan();
    assert_eq!(d.len(), 50);
    assert_eq!((d[49].t, d[49].sigma), (0, 0.0));
}

/// The guided denoiser evaluates [cond; uncond] as one batch: its halves must equal two
/// unguided evaluations (phi: x_cond repeated over 6 frames, text tokens + mask prefix, pooled
/// text), with the unconditional input given explicitly as zeros (the empty-text route) and
/// via `Uncond::Zero`. Same kernels on the same rows, so 1e-5 (batch position can change the
/// conv split, not the math).
#[test]
fn guided_batch_matches_separate_evaluations() {
    let gpu = common::gpu();
    let file = WeightFile::open(fixture::path("unet_video/weights.safetensors")).unwrap();
    let unet = UNet::load(gpu, &file, DType::F32).unwrap();
    let io = Fixture::open("unet_video/io.safetensors");
    let mut g = Graph::new();
    let up = |g: &mut Graph, name: &str, h: &HostTensor| {
        g.constant(
            name,
            ardup_gpu::tensor::Tensor::upload(gpu, h, DType::F32).unwrap(),
        )
    };
    let b = 1;
    let first = |h: HostTensor| {
        let n = h.numel() / h.shape[0];
        let mut s = h.shape.clone();
        s[0] = 1;
        HostTensor::new(s, h.data[..n].to_vec()).unwrap()
    };
    let x = up(&mut g, "x", &first(io.get("input.x_t")));
    let zc = {
        let (a, o) = (
            first(io.get("input.z_active_region")),
            first(io.get("input.z_x0")),
        );
        let mut d = a.data.clone();
        d.extend(&o.data);
        up(&mut g, "z_cond", &HostTensor::new([1, 8, 8, 8], d).unwrap())
    };
    let te = up(&mut g, "te", &first(io.get("input.text_emb")));
    let tok = up(&mut g, "tok", &first(io.get("input.text_tokens")));
    let mask = up(&mut g, "mask", &first(io.get("input.text_mask")));
    let cond = UNetCond {
        x_cond: Some(zc),
        text_emb: Some(te),
        text_tokens: Some(tok),
        text_mask: Some(mask),
    };
    let zero_te = up(&mut g, "zte", &HostTensor::zeros([1, 24]));
    let zero_tok = up(&mut g, "ztok", &HostTensor::zeros([1, 5, 24]));
    let uncond = UNetCond {
        x_cond: None,
        text_emb: Some(zero_te),
        text_tokens: Some(zero_tok),
        text_mask: Some(mask),
    };
    let t = 63;
    let guided =
        UNetDenoiser::new(gpu, &unet, &mut g, b, cond, Some(Uncond::Given(uncond))).unwrap();
    let (gc, gu) = guided.denoise(&mut g, x, t, true).unwrap();
    let zero = UNetDenoiser::new(gpu, &unet, &mut g, b, cond, Some(Uncond::Zero)).unwrap();
    let (_, zu) = zero.denoise(&mut g, x, t, true).unwrap();
    let only_c = UNetDenoiser::new(gpu, &unet, &mut g, b, cond, None).unwrap();
    let (sc, _) = only_c.denoise(&mut g, x, t, false).unwrap();
    let only_u = UNetDenoiser::new(
        gpu,
        &unet,
        &mut g,
        b,
        UNetCond {
            x_cond: Some(zc),
            ..uncond
        },
        None,
    )
    .unwrap();
    let (su, _) = only_u.denoise(&mut g, x, t, false).unwrap();
    for (n, v) in [
        ("gc", gc),
        ("gu", gu.unwrap()),
        ("zu", zu.unwrap()),
        ("sc", sc),
        ("su", su),
    ] {
        g.output(n, v);
    }
    let exe = g.compile(gpu).unwrap();
    exe.run(gpu).unwrap();
    let o = |n: &str| exe.output(n).unwrap().download(gpu).unwrap();
    let (sc, su) = (o("sc"), o("su"));
    assert!(errors(&sc, &su).0 > 1e-3, "text conditioning must matter");
    common::assert_close(&o("gc"), &sc, 1e-5, 0.0, "guided cond half");
    common::assert_close(&o("gu"), &su, 1e-5, 0.0, "guided uncond half (given zeros)");
    common::assert_close(
        &o("zu"),
        &su,
        1e-5,
        0.0,
        "guided uncond half (Uncond::Zero)",
    );
}
