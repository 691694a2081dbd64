//! Elementwise unary ops (activations, affine) and broadcast binary ops (add, sub, mul, div).

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{common_dtype, expect_inputs, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::Gpu;
use crate::tensor::{HostTensor, TensorDesc};

const SHADER: &str = "elementwise";
const WG: u32 = 256;
const MAX_RANK: usize = 8;

uniform_struct! {
    struct Params {
        n: u32,
        rank: u32,
        alpha: f32,
        beta: f32,
        out_shape: [u32; 8],
        a_strides: [u32; 8],
        b_strides: [u32; 8],
    }
}

/// x, y.
const UNARY: Kernel<Params> = Kernel::new(SHADER, "unary", &[ReadOnly, ReadWrite]);
/// lhs, rhs, out.
const BINARY: Kernel<Params> = Kernel::new(SHADER, "binary", &[ReadOnly, ReadOnly, ReadWrite]);

pub const KERNELS: &[KernelContract] = &[UNARY.contract(), BINARY.contract()];

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UnaryKind {
    Identity,
    Silu,
    /// Exact GELU, 0.5 x (1 + erf(x / sqrt 2)).
    GeluErf,
    /// GELU with the tanh approximation.
    GeluTanh,
    /// x * sigmoid(1.702 x) (CLIP).
    QuickGelu,
    /// alpha * x + beta.
    Affine {
        alpha: f32,
        beta: f32,
    },
    Relu,
    Sigmoid,
}

impl UnaryKind {
    /// The `OP` override value of the WGSL kernels (also used by fused epilogues).
    pub fn code(self) -> u32 {
        match self {
            UnaryKind::Identity => 0,
            UnaryKind::Silu => 1,
            UnaryKind::GeluErf => 2,
            UnaryKind::GeluTanh => 3,
            UnaryKind::QuickGelu => 4,
            UnaryKind::Affine { .. } => 5,
            UnaryKind::Relu => 6,
            UnaryKind::Sigmoid => 7,
        }
    }

    /// The CPU reference of the activation (also used by other families' fused epilogues).
    pub fn apply(self, x: f32) -> f32 {
        let sigmoid = |v: f32| 1.0 / (1.0 + (-v).exp());
        match self {
            UnaryKind::Identity => x,
            UnaryKind::Silu => x * sigmoid(x),
            UnaryKind::GeluErf => 0.5 * x * (1.0 + erf(x as f64 / std::f64::consts::SQRT_2) as f32),
            UnaryKind::GeluTanh => {
                let inner = 0.797_884_6 * (x + 0.044715 * x * x * x);
                0.5 * x * (1.0 + inner.tanh())
            }
            UnaryKind::QuickGelu => x * sigmoid(1.702 * x),
            UnaryKind::Affine { alpha, beta } => alpha * x + beta,
            UnaryKind::Relu => x.max(0.0),
            UnaryKind::Sigmoid => sigmoid(x),
        }
    }
}

/// erf in f64 (Numerical Recipes erfc with |relative error| < 1.2e-7), for the CPU reference.
pub fn erf(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.26551223
            + t * (1.00002368
                + t * (0.37409196
                    + t * (0.09678418
                        + t * (-0.18628806
                            + t * (0.27886807
                                + t * (-1.13520398
                                    + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277)))))))))
            .exp();
    if x >= 0.0 {
        1.0 - r
    } else {
        r - 1.0
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unary(pub UnaryKind);

impl Op for Unary {
    fn name(&self) -> &'static str {
        "unary"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        Ok(vec![inputs[0].clone()])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let n = inputs[0].numel();
        let (alpha, beta) = match self.0 {
            UnaryKind::Affine { alpha, beta } => (alpha, beta),
            _ => (1.0, 0.0),
        };
        let params = Params {
            n: n as u32,
            alpha,
            beta,
            ..Zeroable::zeroed()
        };
        Ok(KernelPlan::single(
            UNARY
                .dispatch(inputs[0].dtype, &params)
                .constant("OP", self.0.code() as f64)
                .constant("WG", WG as f64)
                .bind(Bind::input(0))
                .bind(Bind::output(0))
                .workgroups(grid(gpu, n.div_ceil(WG as usize) as u64)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        Ok(vec![HostTensor {
            shape: x.shape.clone(),
            data: x.data.iter().map(|&v| self.0.apply(v)).collect(),
        }])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: inputs[0].numel() as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinaryKind {
    Add,
    Sub,
    Mul,
    Div,
}

impl BinaryKind {
    fn code(self) -> u32 {
        match self {
            BinaryKind::Add => 0,
            BinaryKind::Sub => 1,
            BinaryKind::Mul => 2,
            BinaryKind::Div => 3,
        }
    }

    pub fn apply(self, a: f32, b: f32) -> f32 {
        match self {
            BinaryKind::Add => a + b,
            BinaryKind::Sub => a - b,
            BinaryKind::Mul => a * b,
            BinaryKind::Div => a / b,
        }
    }
}

/// Binary op with numpy broadcasting (shapes aligned at the right; size-1 dims stretch).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Binary(pub BinaryKind);

/// The broadcast result shape of `a` and `b`.
pub fn broadcast_shape(op: &str, a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let rank = a.len().max(b.len());
    let at = |s: &[usize], i: usize| {
        let off = rank - s.len();
        if i < off {
            1
        } else {
            s[i - off]
        }
    };
    (0..rank)
        .map(|i| match (at(a, i), at(b, i)) {
            (x, y) if x == y => Ok(x),
            (1, y) => Ok(y),
            (x, 1) => Ok(x),
            (x, y) => Err(Error::shape(
                op,
                format!("cannot broadcast {a:?} with {b:?} (dim {i}: {x} vs {y})"),
            )),
        })
        .collect()
}

/// Row-major strides of `shape` seen through the broadcast to `out` (0 on stretched dims).
fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
    let off = out.len() - shape.len();
    let mut strides = vec![0; out.len()];
    let mut s = 1;
    for i in (0..shape.len()).rev() {
        strides[off + i] = if shape[i] == 1 { 0 } else { s };
        s *= shape[i];
    }
    strides
}

/// Merges adjacent output dims wherever both inputs continue contiguously (or both broadcast)
/// across them and drops size-1 dims, so the kernel's per-element index loop (one integer
/// division per dim, which lavapipe does lane by lane) runs over as few dims as possible: a
/// same-shape add becomes rank 1, an embedding broadcast over [B, F, C, H, W] rank 3.
fn collapse_dims(
    out: &[usize],
    sa: &[usize],
    sb: &[usize],
) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let (mut shape, mut a, mut b): (Vec<usize>, Vec<usize>, Vec<usize>) = (vec![], vec![], vec![]);
    for d in 0..out.len() {
        if out[d] == 1 {
            continue;
        }
        if let (Some(&la), Some(&lb)) = (a.last(), b.last()) {
            if la == sa[d] * out[d] && lb == sb[d] * out[d] {
                let n = shape.len() - 1;
                shape[n] *= out[d];
                a[n] = sa[d];
                b[n] = sb[d];
                continue;
            }
        }
        shape.push(out[d]);
        a.push(sa[d]);
        b.push(sb[d]);
    }
    if shape.is_empty() {
        return (vec![1], vec![0], vec![0]);
    }
    (shape, a, b)
}

fn pack(v: &[usize]) -> [u32; 8] {
    let mut a = [0u32; 8];
    for (d, x) in a.iter_mut().zip(v) {
        *d = *x as u32;
    }
    a
}

impl Op for Binary {
    fn name(&self) -> &'static str {
        "binary"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 2)?;
        let dtype = common_dtype(self.name(), inputs)?;
        let shape = broadcast_shape(self.name(), &inputs[0].shape, &inputs[1].shape)?;
        if shape.len() > MAX_RANK {
            return Err(Error::shape(
                self.name(),
                format!("rank {} > {MAX_RANK}", shape.len()),
            ));
        }
        Ok(vec![TensorDesc::new(shape, dtype)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let out = &outputs[0].shape;
        let n = outputs[0].numel();
        let (shape, sa, sb) = collapse_dims(
            out,
            &broadcast_strides(&inputs[0].shape, out),
            &broadcast_strides(&inputs[1].shape, out),
        );
        let params = Params {
            n: n as u32,
            rank: shape.len() as u32,
            alpha: 1.0,
            beta: 0.0,
            out_shape: pack(&shape),
            a_strides: pack(&sa),
            b_strides: pack(&sb),
        };
        Ok(KernelPlan::single(
            BINARY
                .dispatch(outputs[0].dtype, &params)
                .constant("OP", self.0.code() as f64)
                .constant("WG", WG as f64)
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::output(0))
                .workgroups(grid(gpu, n.div_ceil(WG as usize) as u64)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let (a, b) = (inputs[0], inputs[1]);
        let out = broadcast_shape(self.name(), &a.shape, &b.shape)?;
        let sa = broadcast_strides(&a.shape, &out);
        let sb = broadcast_strides(&b.shape, &out);
        let n: usize = out.iter().product();
        let mut data = Vec::with_capacity(n);
        for i in 0..n {
            let (mut rem, mut ia, mut ib) = (i, 0, 0);
            for d in (0..out.len()).rev() {
                let c = rem % out[d];
                rem /= out[d];
                ia += c * sa[d];
                ib += c * sb[d];
            }
            data.push(self.0.apply(a.data[ia], b.data[ib]));
        }
        Ok(vec![HostTensor { shape: out, data }])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: outputs[0].numel() as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}
