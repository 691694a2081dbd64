//! Group norm (per frame or across a clip, fused SiLU), layer norm (with and without bias), RMS norm.
//!
//! All three reduce "rows" of a tensor to (mean, rstd) and apply an optional per-channel affine;
//! they share one set of kernels in `shaders/norm.wgsl` (see its header for the row layout). A
//! row that one workgroup can reduce on its own is normalised in a single fused dispatch; longer
//! rows are split across workgroups (partial statistics, combine, apply) so that a few large groups
//! still fill a GPU.

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::inputs::{op_inputs, SlotOrder};
use super::{common_dtype, grid, Bind, Cost, Dispatch, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "norm";
/// Matches `MAX_WG` in the shader, which sizes the reduction arrays.
const MAX_WG: u32 = 256;
/// The reduction keeps (count, mean, M2) per invocation in workgroup memory.
const WG_BYTES_PER_INVOCATION: u32 = 12;

uniform_struct! {
    struct Params {
        rows: u32,
        groups: u32,
        cpg: u32,
        spatial: u32,
        frames: u32,
        seg: u32,
        len: u32,
        splits: u32,
        chunk: u32,
        eps: f32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// Bindings x, gamma, beta, y: absent gamma or beta bind x in their place (the override flags
/// keep the kernel from reading it).
const AFFINE: &[crate::gpu::BindingKind] = &[ReadOnly, ReadOnly, ReadOnly, ReadWrite];
const FUSED: Kernel<Params> = Kernel::new(SHADER, "fused", AFFINE);
const FUSED4: Kernel<Params> = Kernel::new(SHADER, "fused4", AFFINE);
/// x, per-chunk statistics out.
const PARTIAL: Kernel<Params> = Kernel::new(SHADER, "partial", &[ReadOnly, ReadWrite]);
const PARTIAL4: Kernel<Params> = Kernel::new(SHADER, "partial4", &[ReadOnly, ReadWrite]);
/// Per-chunk statistics in, per-row (mean, rstd) out.
const COMBINE: Kernel<Params> = Kernel::new(SHADER, "combine", &[ReadOnly, ReadWrite]);
/// The affine bindings, then the per-row statistics.
const APPLY_BINDINGS: &[crate::gpu::BindingKind] =
    &[ReadOnly, ReadOnly, ReadOnly, ReadWrite, ReadOnly];
const APPLY: Kernel<Params> = Kernel::new(SHADER, "apply", APPLY_BINDINGS);
const APPLY4: Kernel<Params> = Kernel::new(SHADER, "apply4", APPLY_BINDINGS);

pub const KERNELS: &[KernelContract] = &[
    FUSED.contract(),
    FUSED4.contract(),
    PARTIAL.contract(),
    PARTIAL4.contract(),
    COMBINE.contract(),
    APPLY.contract(),
    APPLY4.contract(),
];

/// The row structure of a normalisation, in the terms of the shader header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Rows {
    /// Independent leading blocks (N for images, B for clips, all leading dims for layer norm).
    outer: usize,
    groups: usize,
    /// Channels per group.
    cpg: usize,
    /// Contiguous elements per channel.
    spatial: usize,
    /// Segments one statistic spans (clip frames; 1 otherwise).
    frames: usize,
}

impl Rows {
    fn count(&self) -> usize {
        self.outer * self.groups
    }

    fn seg(&self) -> usize {
        self.cpg * self.spatial
    }

    fn len(&self) -> usize {
        self.frames * self.seg()
    }

    fn channels(&self) -> usize {
        self.groups * self.cpg
    }

    /// Buffer index of element `k` of row `r` and its channel.
    fn locate(&self, r: usize, k: usize) -> (usize, usize) {
        let (outer, g) = (r / self.groups, r % self.groups);
        let (f, o) = (k / self.seg(), k % self.seg());
        let index = ((outer * self.frames + f) * self.groups + g) * self.seg() + o;
        (index, g * self.cpg + o / self.spatial)
    }
}

/// What the apply step does after normalising, besides the affine vectors it is given.
#[derive(Debug, Clone, Copy, Default)]
struct Flags {
    rms: bool,
    silu: bool,
}

op_inputs! {
    /// A norm's inputs by role: x and the per-channel affine vectors.
    pub struct NormInputs<T> {
        x: T,
        gamma: Option<T>,
        beta: Option<T>,
    }
}

/// The positions of group and layer norm's inputs, which take the affine vectors they are
/// given: gamma from two inputs on, beta too from three.
fn affine_slots(count: usize) -> NormInputs<usize> {
    let mut slot = SlotOrder::new();
    NormInputs {
        x: slot.required(),
        gamma: slot.optional(count >= 2),
        beta: slot.optional(count >= 3),
    }
}

/// Workgroup size and the longest row a single workgroup reduces, per adapter class.
struct Tuning {
    wg: u32,
    /// Rows up to this many elements get one workgroup; longer rows are split.
    max_chunk: usize,
    /// Shorter chunks are not worth a separate workgroup.
    min_chunk: usize,
    /// Split rows until about this many workgroups run, to fill the device.
    target_workgroups: usize,
}

fn tuning(gpu: &Gpu) -> Tuning {
    let base = match gpu.class {
        // Two CPU cores: parallelism is cheap to reach, barriers are slow, and every extra
        // dispatch costs ~40 us; split only very long rows. Two 8-wide SIMD rows per workgroup
        // measured best (layer norm [4096, 384]: 75 ms at 16 vs 177 ms at 64, 964 ms at 256).
        AdapterClass::Lavapipe => Tuning {
            wg: 16,
            max_chunk: 1 << 17,
            min_chunk: 1 << 15,
            target_workgroups: 8,
        },
        // Discrete and integrated GPUs want thousands of resident invocations.
        _ => Tuning {
            wg: 256,
            max_chunk: 1 << 15,
            min_chunk: 1 << 12,
            target_workgroups: 1024,
        },
    };
    let storage_wg = gpu.limits.max_compute_workgroup_storage_size / WG_BYTES_PER_INVOCATION;
    let cap = MAX_WG
        .min(gpu.limits.max_compute_invocations_per_workgroup)
        .min(gpu.limits.max_compute_workgroup_size_x)
        .min(storage_wg)
        .max(1);
    // The tree reduction halves the active range each step, so the size must be a power of two.
    let wg = 1u32 << (31 - base.wg.min(cap).leading_zeros());
    Tuning { wg, ..base }
}

/// Chunk length (a multiple of 4, so vec4 kernels never straddle chunks) and number of chunks.
fn split(rows: &Rows, t: &Tuning, override_chunk: Option<usize>) -> (usize, usize) {
    let len = rows.len().max(1);
    let mut splits = t.target_workgroups.div_ceil(rows.count().max(1));
    splits = splits.min(len.div_ceil(t.min_chunk)).max(1);
    splits = splits.max(len.div_ceil(override_chunk.unwrap_or(t.max_chunk).max(1)));
    let chunk = len.div_ceil(splits).div_ceil(4) * 4;
    (chunk, len.div_ceil(chunk))
}

fn plan_rows(
    gpu: &Gpu,
    rows: Rows,
    eps: f32,
    flags: Flags,
    slots: &NormInputs<usize>,
    dtype: DType,
    override_chunk: Option<usize>,
) -> Result<KernelPlan> {
    if rows.count() == 0 || rows.len() == 0 {
        return Ok(KernelPlan::default());
    }
    let t = tuning(gpu);
    let (chunk, splits) = split(&rows, &t, override_chunk);
    let params = Params {
        rows: rows.count() as u32,
        groups: rows.groups as u32,
        cpg: rows.cpg as u32,
        spatial: rows.spatial as u32,
        frames: rows.frames as u32,
        seg: rows.seg() as u32,
        len: rows.len() as u32,
        splits: splits as u32,
        chunk: chunk as u32,
        eps,
        _pad0: 0,
        _pad1: 0,
    };
    let vec4 = rows.seg().is_multiple_of(4);
    let pick = |scalar, vector| if vec4 { vector } else { scalar };
    let kernel = |kernel: Kernel<Params>, label: &'static str| {
        kernel
            .dispatch(dtype, &params)
            .constant("WG", t.wg as f64)
            .constant("RMS", flags.rms as u32 as f64)
            .label(label)
    };
    let affine_inputs = |d: Dispatch| {
        d.bind(Bind::input(slots.x))
            .bind(Bind::input(slots.gamma.unwrap_or(slots.x)))
            .bind(Bind::input(slots.beta.unwrap_or(slots.x)))
            .bind(Bind::output(0))
            .constant("HAS_GAMMA", slots.gamma.is_some() as u32 as f64)
            .constant("HAS_BETA", slots.beta.is_some() as u32 as f64)
            .constant("SILU", flags.silu as u32 as f64)
    };
    let chunks = (rows.count() * splits) as u64;
    if splits == 1 {
        return Ok(KernelPlan::single(
            affine_inputs(kernel(pick(FUSED, FUSED4), "fused")).workgroups(grid(gpu, chunks)),
        ));
    }
    let partial = kernel(pick(PARTIAL, PARTIAL4), "partial")
        .bind(Bind::input(slots.x))
        .bind(Bind::scratch(0))
        .workgroups(grid(gpu, chunks));
    let combine = kernel(COMBINE, "combine")
        .bind(Bind::scratch(0))
        .bind(Bind::scratch(1))
        .workgroups(grid(gpu, rows.count().div_ceil(t.wg as usize) as u64));
    let apply = affine_inputs(kernel(pick(APPLY, APPLY4), "apply"))
        .bind(Bind::scratch(1))
        .workgroups(grid(gpu, chunks));
    Ok(KernelPlan {
        scratch: vec![chunks * 3 * 4, rows.count() as u64 * 2 * 4],
        dispatches: vec![partial, combine, apply],
        ..KernelPlan::default()
    })
}

/// The CPU reference: centred two-pass statistics per row, accumulated in f64 so it is the
/// ground truth for the GPU's f32 merges.
fn cpu_rows(rows: &Rows, eps: f32, flags: Flags, inputs: NormInputs<&HostTensor>) -> HostTensor {
    let x = inputs.x;
    let gamma = inputs.gamma.map(|g| &g.data);
    let beta = inputs.beta.map(|b| &b.data);
    let mut out = vec![0.0f32; x.numel()];
    let n = rows.len() as f64;
    for r in 0..rows.count() {
        let values = || (0..rows.len()).map(|k| x.data[rows.locate(r, k).0] as f64);
        let (mean, rstd) = if flags.rms {
            let ms = values().map(|v| v * v).sum::<f64>() / n;
            (0.0, 1.0 / (ms + eps as f64).sqrt())
        } else {
            let mean = values().sum::<f64>() / n;
            let var = values().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
            (mean, 1.0 / (var + eps as f64).sqrt())
        };
        for k in 0..rows.len() {
            let (i, c) = rows.locate(r, k);
            let mut t = ((x.data[i] as f64 - mean) * rstd) as f32;
            if let Some(g) = gamma {
                t *= g[c];
            }
            if let Some(b) = beta {
                t += b[c];
            }
            if flags.silu {
                t /= 1.0 + (-t).exp();
            }
            out[i] = t;
        }
    }
    HostTensor {
        shape: x.shape.clone(),
        data: out,
    }
}

/// Reads and writes of one pass over the tensor plus the affine vectors; flops count the
/// statistics (about 4 per element) and the apply (about 4, more with SiLU).
fn norm_cost(inputs: &[TensorDesc], outputs: &[TensorDesc], silu: bool) -> Cost {
    let n = inputs[0].numel() as f64;
    Cost {
        flops: n * if silu { 12.0 } else { 8.0 },
        ..Cost::memory(inputs, outputs)
    }
}

/// Checks the affine vectors given are `[channels]`.
fn check_affine(
    op: &str,
    inputs: &NormInputs<&TensorDesc>,
    channels: usize,
    what: &str,
) -> Result<()> {
    for (name, d) in [("gamma", inputs.gamma), ("beta", inputs.beta)] {
        if let Some(d) = d.filter(|d| d.shape != [channels]) {
            return Err(Error::shape(
                op,
                format!(
                    "{name} must be [{channels}] ({what} of x {:?}), found {:?}",
                    inputs.x.shape, d.shape
                ),
            ));
        }
    }
    Ok(())
}

fn expect_input_range(op: &str, inputs: &[TensorDesc], lo: usize, hi: usize) -> Result<()> {
    if inputs.len() < lo || inputs.len() > hi {
        return Err(Error::shape(
            op,
            format!("expects {lo} to {hi} inputs, got {}", inputs.len()),
        ));
    }
    Ok(())
}

/// Which elements share group-norm statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroupNormMode {
    /// x [N, C, *spatial] (any number of spatial dims, including none): per (n, group).
    Image,
    /// A clip, per (b, group) across all frames. x is [B, F, C, H, W] with F = frames, or a
    /// per-frame view [B*F, C, *spatial].
    Clip { frames: usize },
    /// x [B, F, C, H, W], per (b, f, group): the same as `Image` on the [B*F, C, H, W] view.
    PerFrame,
}

/// Group norm with optional gamma [C] and beta [C] (inputs x, gamma, beta) and a fused SiLU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupNorm {
    pub groups: usize,
    pub eps: f32,
    pub silu: bool,
    pub mode: GroupNormMode,
    /// Most elements one workgroup reduces before a group is split across workgroups; `None`
    /// takes the adapter's default. Mainly for tests, to reach the split path on small shapes.
    pub max_chunk: Option<usize>,
}

impl Default for GroupNorm {
    fn default() -> Self {
        GroupNorm {
            groups: 32,
            eps: 1e-5,
            silu: false,
            mode: GroupNormMode::Image,
            max_chunk: None,
        }
    }
}

impl GroupNorm {
    pub fn new(groups: usize, eps: f32) -> Self {
        GroupNorm {
            groups,
            eps,
            ..Default::default()
        }
    }

    pub fn with_silu(mut self, silu: bool) -> Self {
        self.silu = silu;
        self
    }

    pub fn with_mode(mut self, mode: GroupNormMode) -> Self {
        self.mode = mode;
        self
    }

    fn rows(&self, shape: &[usize]) -> Result<Rows> {
        let op = self.name();
        let (outer, frames, c, spatial_dims) = match self.mode {
            GroupNormMode::Image => {
                if shape.len() < 2 {
                    return Err(Error::shape(
                        op,
                        format!("image mode expects x [N, C, *spatial], found {shape:?}"),
                    ));
                }
                (shape[0], 1, shape[1], &shape[2..])
            }
            GroupNormMode::PerFrame => {
                if shape.len() != 5 {
                    return Err(Error::shape(
                        op,
                        format!("per-frame mode expects x [B, F, C, H, W], found {shape:?}"),
                    ));
                }
                (shape[0] * shape[1], 1, shape[2], &shape[3..])
            }
            GroupNormMode::Clip { frames } => clip_dims(op, shape, frames)?,
        };
        if self.groups == 0 || !c.is_multiple_of(self.groups) {
            return Err(Error::shape(
                op,
                format!(
                    "channels C = {c} of x {shape:?} must be divisible by groups = {}",
                    self.groups
                ),
            ));
        }
        Ok(Rows {
            outer,
            groups: self.groups,
            cpg: c / self.groups,
            spatial: spatial_dims.iter().product(),
            frames,
        })
    }

    fn flags(&self) -> Flags {
        Flags {
            rms: false,
            silu: self.silu,
        }
    }
}

/// (outer, frames, C, spatial dims) of a clip in either accepted layout.
fn clip_dims<'a>(
    op: &str,
    shape: &'a [usize],
    frames: usize,
) -> Result<(usize, usize, usize, &'a [usize])> {
    if frames == 0 {
        return Err(Error::shape(op, "clip mode needs frames >= 1"));
    }
    if shape.len() == 5 {
        if shape[1] != frames {
            return Err(Error::shape(
                op,
                format!("clip mode expects x [B, {frames}, C, H, W], found {shape:?}"),
            ));
        }
        return Ok((shape[0], frames, shape[2], &shape[3..]));
    }
    if shape.len() < 2 || !shape[0].is_multiple_of(frames) {
        return Err(Error::shape(
            op,
            format!(
                "clip mode expects x [B, {frames}, C, H, W] or [B*{frames}, C, *spatial], found {shape:?}"
            ),
        ));
    }
    Ok((shape[0] / frames, frames, shape[1], &shape[2..]))
}

impl Op for GroupNorm {
    fn name(&self) -> &'static str {
        "group_norm"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_input_range(self.name(), inputs, 1, 3)?;
        let ins = affine_slots(inputs.len()).take(self.name(), inputs)?;
        common_dtype(self.name(), inputs)?;
        let rows = self.rows(&ins.x.shape)?;
        check_affine(self.name(), &ins, rows.channels(), "channels")?;
        Ok(vec![ins.x.clone()])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let slots = affine_slots(inputs.len());
        let x = slots.take(self.name(), inputs)?.x;
        let rows = self.rows(&x.shape)?;
        let flags = self.flags();
        plan_rows(gpu, rows, self.eps, flags, &slots, x.dtype, self.max_chunk)
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let ins = affine_slots(inputs.len())
            .take(self.name(), inputs)?
            .copied();
        let rows = self.rows(&ins.x.shape)?;
        Ok(vec![cpu_rows(&rows, self.eps, self.flags(), ins)])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        norm_cost(inputs, outputs, self.silu)
    }
}

/// Rows over the last dim of `shape` (layer and RMS norm).
fn last_dim_rows(op: &str, shape: &[usize]) -> Result<Rows> {
    let Some(&d) = shape.last() else {
        return Err(Error::shape(
            op,
            "expects x [..., D] of rank >= 1, found a scalar",
        ));
    };
    Ok(Rows {
        outer: shape[..shape.len() - 1].iter().product(),
        groups: 1,
        cpg: d,
        spatial: 1,
        frames: 1,
    })
}

/// Layer norm over the last dim: inputs x [..., D], then optional gamma [D] and beta [D]
/// (BERT/MiniLM and CLIP use both; some models drop the bias).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerNorm {
    pub eps: f32,
    /// Most elements one workgroup reduces before a row is split; `None` = adapter default.
    pub max_chunk: Option<usize>,
}

impl LayerNorm {
    pub fn new(eps: f32) -> Self {
        LayerNorm {
            eps,
            max_chunk: None,
        }
    }

    const FLAGS: Flags = Flags {
        rms: false,
        silu: false,
    };
}

impl Op for LayerNorm {
    fn name(&self) -> &'static str {
        "layer_norm"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_input_range(self.name(), inputs, 1, 3)?;
        let ins = affine_slots(inputs.len()).take(self.name(), inputs)?;
        common_dtype(self.name(), inputs)?;
        let rows = last_dim_rows(self.name(), &ins.x.shape)?;
        check_affine(self.name(), &ins, rows.channels(), "last dim")?;
        Ok(vec![ins.x.clone()])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let slots = affine_slots(inputs.len());
        let x = slots.take(self.name(), inputs)?.x;
        let rows = last_dim_rows(self.name(), &x.shape)?;
        let flags = Self::FLAGS;
        plan_rows(gpu, rows, self.eps, flags, &slots, x.dtype, self.max_chunk)
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let ins = affine_slots(inputs.len())
            .take(self.name(), inputs)?
            .copied();
        let rows = last_dim_rows(self.name(), &ins.x.shape)?;
        Ok(vec![cpu_rows(&rows, self.eps, Self::FLAGS, ins)])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        norm_cost(inputs, outputs, false)
    }
}

/// RMS norm over the last dim (T5): x * rsqrt(mean(x^2) + eps) * w, inputs x [..., D], w [D].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RmsNorm {
    pub eps: f32,
    /// Most elements one workgroup reduces before a row is split; `None` = adapter default.
    pub max_chunk: Option<usize>,
}

impl RmsNorm {
    pub fn new(eps: f32) -> Self {
        RmsNorm {
            eps,
            max_chunk: None,
        }
    }

    const FLAGS: Flags = Flags {
        rms: true,
        silu: false,
    };

    /// The positions of x and the gain w, the one input it always scales by.
    pub fn input_slots(&self) -> NormInputs<usize> {
        let mut slot = SlotOrder::new();
        NormInputs {
            x: slot.required(),
            gamma: slot.optional(true),
            beta: slot.optional(false),
        }
    }
}

impl Op for RmsNorm {
    fn name(&self) -> &'static str {
        "rms_norm"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        let ins = self.input_slots().take(self.name(), inputs)?;
        common_dtype(self.name(), inputs)?;
        let rows = last_dim_rows(self.name(), &ins.x.shape)?;
        check_affine(self.name(), &ins, rows.channels(), "last dim")?;
        Ok(vec![ins.x.clone()])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let slots = self.input_slots();
        let x = slots.take(self.name(), inputs)?.x;
        let rows = last_dim_rows(self.name(), &x.shape)?;
        let flags = Self::FLAGS;
        plan_rows(gpu, rows, self.eps, flags, &slots, x.dtype, self.max_chunk)
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let ins = self.input_slots().take(self.name(), inputs)?.copied();
        let rows = last_dim_rows(self.name(), &ins.x.shape)?;
        Ok(vec![cpu_rows(&rows, self.eps, Self::FLAGS, ins)])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        norm_cost(inputs, outputs, false)
    }
}
