mod common;

use ardup_gpu::gpu::{AdapterClass, Gpu, GpuOptions};
use ardup_gpu::graph::run_op;
use ardup_gpu::ops::attention::{Attention, AttnKernel, PrefixLayout, QkvOrder, SelfLayout};
use ardup_gpu::ops::{self, Op};
use ardup_gpu::tensor::{DType, HostTensor, Tensor, TensorDesc};
use common::{assert_close, check_op, dtypes, gpu, Rng};

// f32: GPU and CPU differ only in summation order and exp rounding (online vs two-pass
// softmax), a few ulps of outputs that are convex combinations of values in [-1, 1].
// f16 storage: the same f32 math on identically rounded inputs, then the output is rounded to
// f16 (relative 2^-11 ~ 4.9e-4); rtol 2e-3 leaves room for that plus the f32 differences.
fn tol(dtype: DType) -> (f32, f32) {
    match dtype {
        DType::F32 => (2e-5, 2e-5),
        DType::F16 => (5e-4, 2e-3),
        DType::U32 => unreachable!("attention is float-only"),
    }
}

const KERNELS: [AttnKernel; 3] = [AttnKernel::Rows, AttnKernel::Subgroup8, AttnKernel::Tiled];

/// (kernel, storage) pairs of the layout and option tests. Each distinct pipeline costs a cold
/// lavapipe JIT (~0.5 s CPU), so the tiled kernel, whose storage handling is the rows kernel's
/// loader, gets f16 only in `tokens_random_shapes_match_cpu_and_naive`.
fn variants() -> Vec<(AttnKernel, DType)> {
    let mut v: Vec<_> = dtypes()
        .into_iter()
        .flat_map(|d| [(AttnKernel::Rows, d), (AttnKernel::Subgroup8, d)])
        .collect();
    v.push((AttnKernel::Tiled, DType::F32));
    v
}

fn has_8_lane_subgroups(gpu: &Gpu) -> bool {
    gpu.supports_subgroups() && gpu.info.subgroup_min_size == 8 && gpu.info.subgroup_max_size == 8
}

fn planned_entry(op: Attention, inputs: &[Vec<usize>]) -> &'static str {
    let descs: Vec<TensorDesc> = inputs.iter().map(|s| TensorDesc::f32(s.clone())).collect();
    let out = op.infer(&descs).expect("infer");
    op.plan(gpu(), &descs, &out).expect("plan").dispatches[0].entry
}

#[test]
fn subgroup_rows_where_8_lane_subgroups_and_shared_keys() {
    let sg = if has_8_lane_subgroups(gpu()) {
        "rows_sg8"
    } else {
        "rows"
    };
    let forced = |layout| Attention::new(2, layout).kernel(AttnKernel::Subgroup8);
    let adm = vec![vec![6, 64, 192]];
    assert_eq!(
        planned_entry(forced(SelfLayout::TokenQkv(QkvOrder::Legacy)), &adm),
        sg
    );
    let tokens = vec![vec![1, 7, 64]; 3];
    assert_eq!(planned_entry(forced(SelfLayout::Tokens), &tokens), sg);
    // Neighbouring temporal queries (pixels) have different keys: nothing to broadcast.
    let clip = vec![vec![1, 6, 64, 2, 2]; 3];
    assert_eq!(planned_entry(forced(SelfLayout::Temporal), &clip), "rows");
    if gpu().class == AdapterClass::Lavapipe {
        let default = Attention::adm_tokens(2, QkvOrder::Legacy);
        assert_eq!(planned_entry(default, &adm), sg);
        assert_eq!(planned_entry(Attention::temporal(2), &clip), "rows");
    }
}

/// One attention sequence problem, gathered explicitly: q [Tq][D], keys and values [Tk][D], and
/// for each (query, key) an additive term or `None` when the key is hidden.
struct Seq {
    q: Vec<Vec<f32>>,
    k: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

/// Textbook attention in f64: full score rows, softmax, weighted sum.
fn naive(s: &Seq, scale: f32, extra: impl Fn(usize, usize) -> Option<f64>) -> Vec<Vec<f32>> {
    let d = s.q.first().map_or(0, |r| r.len());
    s.q.iter()
        .enumerate()
        .map(|(t, qr)| {
            let logits: Vec<Option<f64>> =
                s.k.iter()
                    .enumerate()
                    .map(|(j, kr)| {
                        let dot: f64 = qr.iter().zip(kr).map(|(a, b)| *a as f64 * *b as f64).sum();
                        extra(t, j).map(|e| dot * scale as f64 + e)
                    })
                    .collect();
            let max = logits
                .iter()
                .flatten()
                .cloned()
                .fold(f64::NEG_INFINITY, f64::max);
            let w: Vec<f64> = logits
                .iter()
                .map(|l| l.map_or(0.0, |l| (l - max).exp()))
                .collect();
            let sum: f64 = w.iter().sum();
            (0..d)
                .map(|c| {
                    let a: f64 = w.iter().zip(&s.v).map(|(w, vr)| w * vr[c] as f64).sum();
                    (a / sum) as f32
                })
                .collect()
        })
        .collect()
}

fn run_gpu(op: Attention, inputs: &[HostTensor], dtype: DType) -> HostTensor {
    let g = gpu();
    let tensors: Vec<Tensor> = inputs
        .iter()
        .map(|h| Tensor::upload(g, h, dtype).expect("upload"))
        .collect();
    let refs: Vec<&Tensor> = tensors.iter().collect();
    let outs = run_op(g, op, &refs).unwrap_or_else(|e| panic!("{op:?}: {e}"));
    outs[0].download(g).expect("download")
}

fn rand(shape: &[usize], rng: &mut Rng, scale: f32) -> HostTensor {
    HostTensor::random(shape.to_vec(), rng.next_u64(), scale)
}

/// [B, T, H*D] row-major: element (b, t, h, d).
fn tok(x: &HostTensor, b: usize, t: usize, h: usize, d: usize, hd: usize) -> f32 {
    let (tn, c) = (x.shape[1], x.shape[2]);
    x.data[(b * tn + t) * c + h * hd + d]
}

/// Sequences of the transformer layout, per (b, h), with an optional prefix prepended.
fn token_seqs(
    q: &HostTensor,
    k: &HostTensor,
    v: &HostTensor,
    prefix: Option<(&HostTensor, &HostTensor)>,
    heads: usize,
    b: usize,
    h: usize,
) -> Seq {
    let hd = q.shape[2] / heads;
    let rows = |x: &HostTensor| -> Vec<Vec<f32>> {
        (0..x.shape[1])
            .map(|t| (0..hd).map(|d| tok(x, b, t, h, d, hd)).collect())
            .collect()
    };
    let (mut ks, mut vs) = (Vec::new(), Vec::new());
    if let Some((pk, pv)) = prefix {
        ks = rows(pk);
        vs = rows(pv);
    }
    ks.extend(rows(k));
    vs.extend(rows(v));
    Seq {
        q: rows(q),
        k: ks,
        v: vs,
    }
}

fn scatter_tokens(out: &mut HostTensor, res: &[Vec<f32>], b: usize, h: usize, hd: usize) {
    let (tn, c) = (out.shape[1], out.shape[2]);
    for (t, r) in res.iter().enumerate() {
        for (d, x) in r.iter().enumerate() {
            out.data[(b * tn + t) * c + h * hd + d] = *x;
        }
    }
}

#[test]
fn tokens_random_shapes_match_cpu_and_naive() {
    let sizes = [1, 7, 33, 130];
    let mut rng = Rng::new(11);
    for case in 0..6 {
        let heads = [1, 4][case % 2];
        let d = [8, 32, 40, 64][rng.range(0, 3)];
        let (tq, tk) = (sizes[rng.range(0, 3)], sizes[rng.range(0, 3)]);
        let b = rng.range(1, 2);
        let c = heads * d;
        let x = [
            rand(&[b, tq, c], &mut rng, 1.0),
            rand(&[b, tk, c], &mut rng, 1.0),
            rand(&[b, tk, c], &mut rng, 1.0),
        ];
        let ctx = format!("tokens b={b} tq={tq} tk={tk} heads={heads} d={d}");
        // The op's CPU reference against an independent gather + f64 softmax.
        let op = Attention::tokens(heads);
        let cpu = ops::run_cpu(&op, &[&x[0], &x[1], &x[2]]).expect("cpu")[0].clone();
        let mut want = HostTensor::zeros(vec![b, tq, c]);
        for bi in 0..b {
            for h in 0..heads {
                let s = token_seqs(&x[0], &x[1], &x[2], None, heads, bi, h);
                let res = naive(&s, 1.0 / (d as f32).sqrt(), |_, _| Some(0.0));
                scatter_tokens(&mut want, &res, bi, h, d);
            }
        }
        assert_close(&cpu, &want, 2e-5, 2e-5, &format!("{ctx} cpu vs naive"));
        for dtype in dtypes() {
            let (atol, rtol) = tol(dtype);
            for kernel in KERNELS {
                check_op(
                    op.kernel(kernel),
                    &x,
                    dtype,
                    atol,
                    rtol,
                    &format!("{ctx} {kernel:?}"),
                );
            }
        }
    }
}

/// ADM's QKVAttentionLegacy / QKVAttention on [N, 3*H*D, T], written as the PyTorch reshapes.
fn adm_reference(qkv: &HostTensor, heads: usize, order: QkvOrder) -> HostTensor {
    let (n, c3, t) = (qkv.shape[0], qkv.shape[1], qkv.shape[2]);
    let (c, d) = (c3 / 3, c3 / 3 / heads);
    let at = |b: usize, ch: usize, s: usize| qkv.data[(b * c3 + ch) * t + s];
    // Channel of part (0 q, 1 k, 2 v), head h, dim e.
    let channel = |part: usize, h: usize, e: usize| match order {
        // reshape(N*H, 3*D, T).split(D, dim=1)
        QkvOrder::Legacy => h * 3 * d + part * d + e,
        // chunk(3, dim=1), then each reshaped (N*H, D, T)
        QkvOrder::New => part * c + h * d + e,
    };
    let mut out = HostTensor::zeros(vec![n, c, t]);
    for b in 0..n {
        for h in 0..heads {
            let rows = |part: usize| -> Vec<Vec<f32>> {
                (0..t)
                    .map(|s| (0..d).map(|e| at(b, channel(part, h, e), s)).collect())
                    .collect()
            };
            let seq = Seq {
                q: rows(0),
                k: rows(1),
                v: rows(2),
            };
            // ADM scales q and k by D^-1/4 each: 1/sqrt(D) overall.
            let res = naive(&seq, 1.0 / (d as f32).sqrt(), |_, _| Some(0.0));
            for (s, r) in res.iter().enumerate() {
                for (e, x) in r.iter().enumerate() {
                    out.data[(b * c + h * d + e) * t + s] = *x;
                }
            }
        }
    }
    out
}

#[test]
fn adm_qkv_orders_match_pytorch_reshapes() {
    let mut rng = Rng::new(12);
    for (order, (n, heads, d, t)) in [
        (QkvOrder::Legacy, (2, 4, 8, 33)),
        (QkvOrder::New, (1, 4, 32, 7)),
        (QkvOrder::Legacy, (1, 1, 40, 1)),
        (QkvOrder::New, (2, 1, 8, 130)),
    ] {
        let qkv = rand(&[n, 3 * heads * d, t], &mut rng, 1.0);
        for (kernel, dtype) in variants() {
            let want = adm_reference(&qkv.rounded(dtype), heads, order);
            let (atol, rtol) = tol(dtype);
            let got = run_gpu(
                Attention::adm(heads, order).kernel(kernel),
                std::slice::from_ref(&qkv),
                dtype,
            );
            let ctx = format!("adm {order:?} n={n} heads={heads} d={d} t={t} {kernel:?} {dtype:?}");
            assert_close(&got, &want, atol, rtol, &ctx);
        }
    }
}

#[test]
fn temporal_attention_over_clip_frames() {
    let mut rng = Rng::new(13);
    for (b, f, heads, d, hh, w) in [(2, 6, 4, 8, 3, 5), (1, 7, 1, 32, 1, 1), (1, 1, 2, 40, 2, 2)] {
        let c = heads * d;
        let shape = [b, f, c, hh, w];
        let x: Vec<HostTensor> = (0..3).map(|_| rand(&shape, &mut rng, 1.0)).collect();
        for (kernel, dtype) in variants() {
            let xr: Vec<HostTensor> = x.iter().map(|t| t.rounded(dtype)).collect();
            let px = hh * w;
            let at = |t: &HostTensor, bi: usize, fi: usize, ch: usize, p: usize| {
                t.data[((bi * f + fi) * c + ch) * px + p]
            };
            let mut want = HostTensor::zeros(shape.to_vec());
            for bi in 0..b {
                for p in 0..px {
                    for h in 0..heads {
                        let rows = |t: &HostTensor| -> Vec<Vec<f32>> {
                            (0..f)
                                .map(|fi| (0..d).map(|e| at(t, bi, fi, h * d + e, p)).collect())
                                .collect()
                        };
                        let seq = Seq {
                            q: rows(&xr[0]),
                            k: rows(&xr[1]),
                            v: rows(&xr[2]),
                        };
                        let res = naive(&seq, 1.0 / (d as f32).sqrt(), |_, _| Some(0.0));
                        for (fi, r) in res.iter().enumerate() {
                            for (e, v) in r.iter().enumerate() {
                                want.data[((bi * f + fi) * c + h * d + e) * px + p] = *v;
                            }
                        }
                    }
                }
            }
            let (atol, rtol) = tol(dtype);
            let got = run_gpu(Attention::temporal(heads).kernel(kernel), &x, dtype);
            let ctx = format!("temporal {shape:?} heads={heads} {kernel:?} {dtype:?}");
            assert_close(&got, &want, atol, rtol, &ctx);
        }
    }
}

#[test]
fn bias_causal_and_scale_match_cpu() {
    let mut rng = Rng::new(14);
    for (case, (b, tq, tk, heads, d)) in [
        (2, 7, 33, 4, 8),
        (1, 33, 7, 1, 32),
        (1, 130, 130, 4, 8),
        (1, 1, 1, 1, 40),
        (1, 130, 33, 4, 32),
        (1, 33, 130, 1, 8),
    ]
    .into_iter()
    .enumerate()
    {
        let c = heads * d;
        let x = [
            rand(&[b, tq, c], &mut rng, 1.0),
            rand(&[b, tk, c], &mut rng, 1.0),
            rand(&[b, tk, c], &mut rng, 1.0),
            rand(&[heads, tq, tk], &mut rng, 3.0),
        ];
        // Each shape gets one option mix (all mixes meet odd Tq != Tk somewhere).
        let op = [
            Attention::tokens(heads).with_bias().scale(1.0),
            Attention::tokens(heads).causal(),
            Attention::tokens(heads).causal().with_bias().scale(0.3),
        ][case % 3];
        let inputs = &x[..3 + op.bias as usize];
        for (kernel, dtype) in variants() {
            let (atol, rtol) = tol(dtype);
            let ctx = format!("b={b} tq={tq} tk={tk} heads={heads} d={d} {op:?}");
            check_op(op.kernel(kernel), inputs, dtype, atol, rtol, &ctx);
        }
    }
    // The CPU reference's causal mask and bias against the f64 gather.
    let (tq, tk, d) = (9, 13, 8);
    let x = [
        rand(&[1, tq, d], &mut rng, 1.0),
        rand(&[1, tk, d], &mut rng, 1.0),
        rand(&[1, tk, d], &mut rng, 1.0),
        rand(&[1, tq, tk], &mut rng, 3.0),
    ];
    let op = Attention::tokens(1).causal().with_bias().scale(1.0);
    let cpu = ops::run_cpu(&op, &[&x[0], &x[1], &x[2], &x[3]]).expect("cpu")[0].clone();
    let s = token_seqs(&x[0], &x[1], &x[2], None, 1, 0, 0);
    let res = naive(&s, 1.0, |t, j| {
        (j <= t).then(|| x[3].data[t * tk + j] as f64)
    });
    let mut want = HostTensor::zeros(vec![1, tq, d]);
    scatter_tokens(&mut want, &res, 0, 0, d);
    assert_close(&cpu, &want, 2e-5, 2e-5, "causal+bias cpu vs naive");
}

#[test]
fn prefix_kv_with_and_without_padding_mask() {
    let mut rng = Rng::new(15);
    let (b, tq, l, heads, d) = (2, 33, 7, 4, 8);
    let c = heads * d;
    let q = rand(&[b, tq, c], &mut rng, 1.0);
    let k = rand(&[b, tq, c], &mut rng, 1.0);
    let v = rand(&[b, tq, c], &mut rng, 1.0);
    let pk = rand(&[b, l, c], &mut rng, 1.0);
    let pv = rand(&[b, l, c], &mut rng, 1.0);
    // Batch 0 keeps the first 3 text tokens, batch 1 keeps all but the last.
    let mask = HostTensor::from_fn(vec![b, l], |i| {
        let (bi, j) = (i / l, i % l);
        (j < [3, l - 1][bi]) as u32 as f32
    });
    for masked in [false, true] {
        let mut want = HostTensor::zeros(vec![b, tq, c]);
        for bi in 0..b {
            for h in 0..heads {
                let s = token_seqs(&q, &k, &v, Some((&pk, &pv)), heads, bi, h);
                let keep = |_: usize, j: usize| {
                    (!masked || j >= l || mask.data[bi * l + j] != 0.0).then_some(0.0)
                };
                let res = naive(&s, 1.0 / (d as f32).sqrt(), keep);
                scatter_tokens(&mut want, &res, bi, h, d);
            }
        }
        let mut inputs = vec![q.clone(), k.clone(), v.clone(), pk.clone(), pv.clone()];
        if masked {
            inputs.push(mask.clone());
        }
        let op = Attention::tokens(heads).with_prefix(PrefixLayout::Tokens, masked);
        let cpu = ops::run_cpu(&op, &inputs.iter().collect::<Vec<_>>()).expect("cpu")[0].clone();
        assert_close(
            &cpu,
            &want,
            2e-5,
            2e-5,
            &format!("prefix masked={masked} cpu vs naive"),
        );
        for (kernel, dtype) in variants() {
            let (atol, rtol) = tol(dtype);
            let ctx = format!("prefix tokens masked={masked} {kernel:?}");
            check_op(op.kernel(kernel), &inputs, dtype, atol, rtol, &ctx);
        }
    }
}

#[test]
fn glide_encoder_kv_prefix_on_adm_qkv() {
    let mut rng = Rng::new(16);
    let (n, heads, d, t, l) = (2, 2, 32, 7, 5);
    let c = heads * d;
    let qkv = rand(&[n, 3 * c, t], &mut rng, 1.0);
    let ekv = rand(&[n, 2 * c, l], &mut rng, 1.0);
    let mask = HostTensor::from_fn(vec![n, l], |i| ((i % l) % 2 == 0) as u32 as f32);
    // GLIDE: ek, ev = encoder_kv.reshape(N*H, 2*D, L).split(D); k = cat([ek, k]), v likewise.
    let mut want = HostTensor::zeros(vec![n, c, t]);
    for b in 0..n {
        for h in 0..heads {
            let q_at = |ch: usize, s: usize| qkv.data[(b * 3 * c + ch) * t + s];
            let e_at = |ch: usize, s: usize| ekv.data[(b * 2 * c + ch) * l + s];
            let qkv_rows = |part: usize| -> Vec<Vec<f32>> {
                (0..t)
                    .map(|s| (0..d).map(|e| q_at(h * 3 * d + part * d + e, s)).collect())
                    .collect()
            };
            let e_rows = |part: usize| -> Vec<Vec<f32>> {
                (0..l)
                    .map(|s| (0..d).map(|e| e_at(h * 2 * d + part * d + e, s)).collect())
                    .collect()
            };
            let mut ks = e_rows(0);
            ks.extend(qkv_rows(1));
            let mut vs = e_rows(1);
            vs.extend(qkv_rows(2));
            let seq = Seq {
                q: qkv_rows(0),
                k: ks,
                v: vs,
            };
            let keep = |_: usize, j: usize| (j >= l || mask.data[b * l + j] != 0.0).then_some(0.0);
            let res = naive(&seq, 1.0 / (d as f32).sqrt(), keep);
            for (s, r) in res.iter().enumerate() {
                for (e, x) in r.iter().enumerate() {
                    want.data[(b * c + h * d + e) * t + s] = *x;
                }
            }
        }
    }
    let op =
        Attention::adm(heads, QkvOrder::Legacy).with_prefix(PrefixLayout::ChannelFirstKv, true);
    let inputs = [qkv, ekv, mask];
    for kernel in KERNELS {
        // f32 only: the explicit reference here reads the unrounded inputs.
        let got = run_gpu(op.kernel(kernel), &inputs, DType::F32);
        assert_close(&got, &want, 2e-5, 2e-5, &format!("glide {kernel:?}"));
    }
}

#[test]
fn without_subgroups_the_subgroup_kernel_runs_rows() {
    // ARDUP_NO_SUBGROUPS=1: attention_sg.wgsl would not compile; the plain rows kernel serves.
    let options = GpuOptions {
        no_subgroups: true,
        ..GpuOptions::from_env()
    };
    let g = Gpu::new(&options).expect("a wgpu adapter");
    assert!(!g.supports_subgroups());
    let op = Attention::adm_tokens(2, QkvOrder::New).kernel(AttnKernel::Subgroup8);
    let qkv = rand(&[2, 9, 3 * 2 * 8], &mut Rng::new(19), 1.0);
    let descs = [qkv.desc(DType::F32)];
    let out = op.infer(&descs).expect("infer");
    assert_eq!(
        op.plan(&g, &descs, &out).expect("plan").dispatches[0].entry,
        "rows"
    );
    let t = Tensor::upload(&g, &qkv, DType::F32).expect("upload");
    let got = run_op(&g, op, &[&t]).expect("run")[0]
        .download(&g)
        .expect("download");
    let want = ops::run_cpu(&op, &[&qkv]).expect("cpu")[0].clone();
    assert_close(&got, &want, 2e-5, 2e-5, "no subgroups");
}

/// [N, 3*H*D, T] -> [N, T, 3*H*D].
fn token_major(x: &HostTensor) -> HostTensor {
    let (n, c3, t) = (x.shape[0], x.shape[1], x.shape[2]);
    HostTensor::from_fn(vec![n, t, c3], |i| {
        let (b, s, ch) = (i / (t * c3), i / c3 % t, i % c3);
        x.data[(b * c3 + ch) * t + s]
    })
}

#[test]
fn token_qkv_matches_cpu_and_channel_first_layout() {
    let mut rng = Rng::new(18);
    // (n, heads, d, t, prefix tokens (0: none), prefix masked); odd T, D % 4 != 0 (no vector
    // loads), T of one token and of several query tiles.
    for (case, (n, heads, d, t, l, masked)) in [
        (2, 2, 32, 16, 0, false),
        (1, 3, 8, 33, 0, false),
        (2, 2, 6, 7, 5, true),
        (1, 1, 40, 64, 3, false),
        (3, 4, 8, 1, 4, true),
        (1, 2, 12, 130, 6, true),
        (2, 1, 5, 9, 0, false),
    ]
    .into_iter()
    .enumerate()
    {
        let order = [QkvOrder::Legacy, QkvOrder::New][case % 2];
        let c = heads * d;
        let cf = rand(&[n, 3 * c, t], &mut rng, 1.0);
        let mut extra = Vec::new();
        let mut op_t = Attention::adm_tokens(heads, order);
        let mut op_c = Attention::adm(heads, order);
        if l > 0 {
            extra.push(rand(&[n, 2 * c, l], &mut rng, 1.0));
            if masked {
                // Batch b keeps its first b + 1 text tokens (at least one hidden where l > b + 1).
                extra.push(HostTensor::from_fn(vec![n, l], |i| {
                    ((i % l) <= i / l) as u32 as f32
                }));
            }
            op_t = op_t.with_prefix(PrefixLayout::ChannelFirstKv, masked);
            op_c = op_c.with_prefix(PrefixLayout::ChannelFirstKv, masked);
        }
        let mut x_t = vec![token_major(&cf)];
        x_t.extend(extra.iter().cloned());
        let mut x_c = vec![cf.clone()];
        x_c.extend(extra.iter().cloned());
        let ctx =
            format!("token qkv {order:?} n={n} heads={heads} d={d} t={t} l={l} masked={masked}");
        // The CPU reference reads the same numbers through either view, in the same order.
        let cpu_t = ops::run_cpu(&op_t, &x_t.iter().collect::<Vec<_>>()).expect("cpu")[0].clone();
        let cpu_c = ops::run_cpu(&op_c, &x_c.iter().collect::<Vec<_>>()).expect("cpu")[0].clone();
        assert_close(
            &cpu_t,
            &cpu_c,
            0.0,
            0.0,
            &format!("{ctx} cpu token vs channel-first"),
        );
        if l == 0 {
            let want = adm_reference(&cf, heads, order);
            assert_close(&cpu_t, &want, 2e-5, 2e-5, &format!("{ctx} cpu vs pytorch"));
        }
        for (kernel, dtype) in variants() {
            let (atol, rtol) = tol(dtype);
            check_op(
                op_t.kernel(kernel),
                &x_t,
                dtype,
                atol,
                rtol,
                &format!("{ctx} {kernel:?}"),
            );
        }
        let got_t = run_gpu(op_t, &x_t, DType::F32);
        let got_c = run_gpu(op_c, &x_c, DType::F32);
        assert_close(
            &got_t,
            &got_c,
            2e-5,
            2e-5,
            &format!("{ctx} gpu token vs channel-first"),
        );
    }
}

#[test]
fn large_logits_stay_finite_and_accurate() {
    let mut rng = Rng::new(17);
    let (b, t, heads, d) = (1, 33, 4, 64);
    let c = heads * d;
    // q and k in [-2.5, 2.5] with D = 64 give logits up to ~50 after 1/sqrt(D) scaling; a
    // kernel without max subtraction overflows exp at 88.
    let mut q = rand(&[b, t, c], &mut rng, 2.5);
    let k = rand(&[b, t, c], &mut rng, 2.5);
    // Make one key dominate each query so logits of ~50 really occur.
    for r in 0..t {
        for e in 0..c {
            q.data[r * c + e] = k.data[((r * 7) % t) * c + e];
        }
    }
    let v = rand(&[b, t, c], &mut rng, 1.0);
    let x = [q, k, v];
    for (kernel, dtype) in variants() {
        // Logits of ~50 carry f32 rounding of ~50 * 1e-7 * sqrt(D) into the exponent, so f32
        // gets 5e-5 here; f16 keeps its output-rounding bound.
        let (atol, rtol) = match dtype {
            DType::F32 => (5e-5, 5e-5),
            _ => tol(dtype),
        };
        check_op(
            Attention::tokens(heads).kernel(kernel),
            &x,
            dtype,
            atol,
            rtol,
            &format!("large logits {kernel:?}"),
        );
    }
}

#[test]
fn shape_errors_are_reported_not_panics() {
    let d = |s: &[usize]| TensorDesc::f32(s.to_vec());
    let msg = |op: Attention, inputs: &[TensorDesc]| op.infer(inputs).unwrap_err().to_string();
    let e = msg(
        Attention::tokens(2),
        &[d(&[1, 4, 16]), d(&[1, 5, 8]), d(&[1, 5, 8])],
    );
    assert!(e.contains("head dim mismatch"), "{e}");
    let e = msg(
        Attention::tokens(3),
        &[d(&[1, 4, 16]), d(&[1, 5, 16]), d(&[1, 5, 16])],
    );
    assert!(e.contains("multiple of 3 heads"), "{e}");
    let e = msg(
        Attention::tokens(2).with_bias(),
        &[
            d(&[1, 4, 16]),
            d(&[1, 5, 16]),
            d(&[1, 5, 16]),
            d(&[2, 5, 4]),
        ],
    );
    assert!(
        e.contains("bias [heads, Tq, Tk] expected [2, 4, 5], found [2, 5, 4]"),
        "{e}"
    );
    let e = msg(Attention::adm(2, QkvOrder::Legacy), &[d(&[1, 16, 4])]);
    assert!(e.contains("3*H*D"), "{e}");
    let e = msg(Attention::adm_tokens(2, QkvOrder::New), &[d(&[1, 4, 16])]);
    assert!(e.contains("qkv [N, T, 3*H*D]"), "{e}");
    let e = msg(Attention::tokens(1), &[d(&[1, 4, 16]), d(&[1, 5, 16])]);
    assert!(e.contains("expects 3 inputs"), "{e}");
    let e = msg(
        Attention::tokens(2).with_prefix(PrefixLayout::Tokens, true),
        &[
            d(&[1, 4, 16]),
            d(&[1, 5, 16]),
            d(&[1, 5, 16]),
            d(&[1, 3, 16]),
            d(&[1, 3, 16]),
            d(&[1, 4]),
        ],
    );
    assert!(
        e.contains("prefix_mask [B, L] expected [1, 3], found [1, 4]"),
        "{e}"
    );
    let e = msg(
        Attention::tokens(1),
        &[d(&[1, 4, 256]), d(&[1, 5, 256]), d(&[1, 5, 256])],
    );
    assert!(e.contains("exceeds the supported 128"), "{e}");
    // Through the GPU path too: the error comes back from graph building, no panic.
    let g = gpu();
    let t = |s: &[usize]| Tensor::upload(g, &HostTensor::zeros(s.to_vec()), DType::F32).unwrap();
    let err = run_op(
        g,
        Attention::tokens(2),
        &[&t(&[1, 4, 16]), &t(&[1, 5, 8]), &t(&[1, 5, 8])],
    )
    .unwrap_err();
    assert!(err.to_string().contains("head dim mismatch"), "{err}");
}
