//! Data-movement and small model ops: upsample, concat, slice, permute, cast, embedding gather,
//! token mean, timestep embedding, scale-shift.
//!
//! Data movement is bit-exact (elements are copied, never converted); `Cast` converts on bit
//! patterns with round-to-nearest-even. Element counts must fit in u32 (the kernels index in u32;
//! the binding limit is far below that on every adapter we target).

use super::contract::{uniform_struct, Kernel, KernelContract, UniformBlock};
use super::{common_dtype, expect_inputs, grid, Bind, Cost, Dispatch, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, BindingKind, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "tensor";
const MAX_RANK: usize = 8;

/// Invocations per workgroup. lavapipe runs a workgroup as a loop over 8-wide SIMD on one
/// thread, so small groups keep both cores busy on small tensors; GPUs want wider groups.
fn workgroup_size(gpu: &Gpu) -> u32 {
    let wanted = match gpu.class {
        AdapterClass::Lavapipe => 64,
        _ => 256,
    };
    wanted
        .min(gpu.limits.max_compute_invocations_per_workgroup)
        .min(gpu.limits.max_compute_workgroup_size_x)
        .max(1)
}

/// A dispatch of `kernel` with one invocation per item, `items` of them.
fn linear_dispatch<P: UniformBlock>(
    gpu: &Gpu,
    kernel: Kernel<P>,
    dtype: DType,
    items: usize,
    params: &P,
) -> Dispatch {
    let wg = workgroup_size(gpu);
    kernel
        .dispatch(dtype, params)
        .constant("WG", wg as f64)
        .workgroups(grid(gpu, items.div_ceil(wg as usize) as u64))
}

/// A dispatch of `kernel` on a (chunk of a row, row) grid: x covers `len` items of a row, y and z
/// fold `rows`. None if one row needs more workgroups than a grid dimension allows.
fn row_dispatch<P: UniformBlock>(
    gpu: &Gpu,
    kernel: Kernel<P>,
    dtype: DType,
    rows: usize,
    len: usize,
    params: &P,
) -> Option<Dispatch> {
    let wg = workgroup_size(gpu);
    let limit = gpu.limits.max_compute_workgroups_per_dimension.max(1) as usize;
    let chunks = len.div_ceil(wg as usize).max(1);
    let y = rows.clamp(1, limit);
    let z = rows.div_ceil(y).max(1);
    if chunks > limit || z > limit {
        return None;
    }
    Some(
        kernel
            .dispatch(dtype, params)
            .constant("WG", wg as f64)
            .workgroups([chunks as u32, y as u32, z as u32]),
    )
}

/// `n` as a kernel index, or an error naming the op.
fn index_u32(op: &str, n: usize) -> Result<u32> {
    u32::try_from(n).map_err(|_| {
        Error::shape(
            op,
            format!("{n} elements exceed the u32 indexing of the kernels"),
        )
    })
}

fn float_dtype(op: &str, d: &TensorDesc, what: &str) -> Result<()> {
    match d.dtype {
        DType::F32 | DType::F16 => Ok(()),
        DType::U32 => Err(Error::shape(
            op,
            format!("{what} must be f32 or f16, found {d}"),
        )),
    }
}

fn pack8(v: &[usize]) -> [u32; 8] {
    let mut a = [0u32; 8];
    for (d, x) in a.iter_mut().zip(v) {
        *d = *x as u32;
    }
    a
}

fn row_major_strides(shape: &[usize]) -> Vec<usize> {
    let mut strides = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        strides[i] = strides[i + 1] * shape[i + 1];
    }
    strides
}

/// (outer, dim, inner) of `shape` around `axis`: the [outer, dim * inner] row view.
fn split_at_axis(shape: &[usize], axis: usize) -> (usize, usize, usize) {
    let outer = shape[..axis].iter().product();
    let inner = shape[axis + 1..].iter().product();
    (outer, shape[axis], inner)
}

// ---------------------------------------------------------------------------------------------

uniform_struct! {
    struct UpsampleParams {
        /// Input elements (vec4s for the vec4 entry).
        n: u32,
        h: u32,
        w: u32,
        _pad: u32,
    }
}

uniform_struct! {
    struct ConcatParams {
        /// Output elements; rows for the vec4 entry, whose lengths are then in vec4s.
        n: u32,
        /// Row lengths of a and b.
        la: u32,
        lb: u32,
        _pad: u32,
    }
}

uniform_struct! {
    /// In elements, or vec4s for the vec4 entry.
    struct SliceParams {
        /// Output elements.
        n: u32,
        /// Output and input row lengths.
        l_out: u32,
        l_in: u32,
        /// Offset of the slice within an input row.
        start: u32,
    }
}

uniform_struct! {
    struct TransposeParams {
        batch: u32,
        rows: u32,
        cols: u32,
        _pad: u32,
    }
}

uniform_struct! {
    struct CastParams {
        n: u32,
        /// u32 words of the f16 side (or of the copy), ceil(n / 2).
        words: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

uniform_struct! {
    struct GatherParams {
        /// Output elements (vec4s for the vec4 entry).
        n: u32,
        /// Row length of the table, in the same units.
        d: u32,
        vocab: u32,
        _pad: u32,
    }
}

uniform_struct! {
    struct MeanParams {
        b: u32,
        t: u32,
        d: u32,
        _pad: u32,
    }
}

uniform_struct! {
    /// In elements, or vec4s for the vec4 entry.
    struct ScaleShiftParams {
        n: u32,
        c: u32,
        /// Spatial elements per channel.
        s: u32,
        /// Frames per embedding row.
        g: u32,
    }
}

/// Input, output.
const IN_OUT: &[BindingKind] = &[ReadOnly, ReadWrite];
/// Two inputs, output.
const IN2_OUT: &[BindingKind] = &[ReadOnly, ReadOnly, ReadWrite];
const UPSAMPLE2X: Kernel<UpsampleParams> = Kernel::new(SHADER, "upsample2x", IN_OUT);
const UPSAMPLE2X_VEC4: Kernel<UpsampleParams> = Kernel::new(SHADER, "upsample2x_vec4", IN_OUT);
const CONCAT: Kernel<ConcatParams> = Kernel::new(SHADER, "concat", IN2_OUT);
const CONCAT_VEC4: Kernel<ConcatParams> = Kernel::new(SHADER, "concat_vec4", IN2_OUT);
const SLICE: Kernel<SliceParams> = Kernel::new(SHADER, "slice", IN_OUT);
const SLICE_VEC4: Kernel<SliceParams> = Kernel::new(SHADER, "slice_vec4", IN_OUT);
const PERMUTE: Kernel<PermuteParams> = Kernel::new(SHADER, "permute", IN_OUT);
const TRANSPOSE4X4: Kernel<TransposeParams> = Kernel::new(SHADER, "transpose4x4", IN_OUT);
const CAST_F32_F16: Kernel<CastParams> = Kernel::new(SHADER, "cast_f32_f16", IN_OUT);
const CAST_F16_F32: Kernel<CastParams> = Kernel::new(SHADER, "cast_f16_f32", IN_OUT);
const COPY_WORDS: Kernel<CastParams> = Kernel::new(SHADER, "copy_words", IN_OUT);
/// Token ids, table, output.
const GATHER: Kernel<GatherParams> = Kernel::new(SHADER, "gather", IN2_OUT);
const GATHER_VEC4: Kernel<GatherParams> = Kernel::new(SHADER, "gather_vec4", IN2_OUT);
const MEAN_TOKENS: Kernel<MeanParams> = Kernel::new(SHADER, "mean_tokens", IN_OUT);
/// Tokens, key mask, output.
const MEAN_TOKENS_MASKED: Kernel<MeanParams> = Kernel::new(SHADER, "mean_tokens_masked", IN2_OUT);
const TIMESTEP_EMBEDDING: Kernel<TimestepParams> =
    Kernel::new(SHADER, "timestep_embedding", IN_OUT);
/// x, per-row embedding (scale, shift), output.
const SCALE_SHIFT: Kernel<ScaleShiftParams> = Kernel::new(SHADER, "scale_shift", IN2_OUT);
const SCALE_SHIFT_VEC4: Kernel<ScaleShiftParams> = Kernel::new(SHADER, "scale_shift_vec4", IN2_OUT);

pub const KERNELS: &[KernelContract] = &[
    UPSAMPLE2X.contract(),
    UPSAMPLE2X_VEC4.contract(),
    CONCAT.contract(),
    CONCAT_VEC4.contract(),
    SLICE.contract(),
    SLICE_VEC4.contract(),
    PERMUTE.contract(),
    TRANSPOSE4X4.contract(),
    CAST_F32_F16.contract(),
    CAST_F16_F32.contract(),
    COPY_WORDS.contract(),
    GATHER.contract(),
    GATHER_VEC4.contract(),
    MEAN_TOKENS.contract(),
    MEAN_TOKENS_MASKED.contract(),
    TIMESTEP_EMBEDDING.contract(),
    SCALE_SHIFT.contract(),
    SCALE_SHIFT_VEC4.contract(),
];

/// Nearest-neighbour 2x upsample of the last two dims: [.., H, W] -> [.., 2H, 2W] (NCHW images,
/// or clips [B, F, C, H, W]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Upsample2x;

impl Op for Upsample2x {
    fn name(&self) -> &'static str {
        "upsample2x"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        let x = &inputs[0];
        if x.rank() < 2 {
            return Err(Error::shape(
                self.name(),
                format!("expects [.., H, W] (rank >= 2), found {x}"),
            ));
        }
        let mut shape = x.shape.clone();
        let r = shape.len();
        shape[r - 2] *= 2;
        shape[r - 1] *= 2;
        index_u32(self.name(), x.numel() * 4)?;
        Ok(vec![x.with_shape(shape)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let x = &inputs[0];
        let n = x.numel();
        let params = UpsampleParams {
            n: n as u32,
            h: x.dim(-2) as u32,
            w: x.dim(-1) as u32,
            _pad: 0,
        };
        let (entry, items) = if x.dim(-1).is_multiple_of(4) {
            (UPSAMPLE2X_VEC4, n / 4)
        } else {
            (UPSAMPLE2X, n)
        };
        Ok(KernelPlan::single(
            linear_dispatch(gpu, entry, x.dtype, items, &params)
                .bind(Bind::input(0))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        let r = x.shape.len();
        let (h, w) = (x.shape[r - 2], x.shape[r - 1]);
        let mut shape = x.shape.clone();
        shape[r - 2] = 2 * h;
        shape[r - 1] = 2 * w;
        let out = HostTensor::from_fn(shape, |i| {
            let (plane, rem) = (i / (4 * h * w), i % (4 * h * w));
            let (oy, ox) = (rem / (2 * w), rem % (2 * w));
            x.data[plane * h * w + (oy / 2) * w + ox / 2]
        });
        Ok(vec![out])
    }
}

// ---------------------------------------------------------------------------------------------

/// Concatenation of two tensors along `axis` (any rank <= 8; same dtype; other dims equal).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Concat {
    pub axis: usize,
}

impl Op for Concat {
    fn name(&self) -> &'static str {
        "concat"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 2)?;
        let dtype = common_dtype(self.name(), inputs)?;
        let (a, b) = (&inputs[0].shape, &inputs[1].shape);
        let rank = a.len();
        if rank == 0 || rank > MAX_RANK || self.axis >= rank {
            return Err(Error::shape(
                self.name(),
                format!(
                    "axis {} needs rank in 1..={MAX_RANK} with axis < rank, found {a:?}",
                    self.axis
                ),
            ));
        }
        let others_match = b.len() == rank && (0..rank).all(|d| d == self.axis || a[d] == b[d]);
        if !others_match {
            return Err(Error::shape(
                self.name(),
                format!(
                    "along axis {}: expected {b:?} to match {a:?} in every other dim",
                    self.axis
                ),
            ));
        }
        let mut shape = a.clone();
        shape[self.axis] += b[self.axis];
        let out = TensorDesc::new(shape, dtype);
        index_u32(self.name(), out.numel())?;
        Ok(vec![out])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let (outer, da, inner) = split_at_axis(&inputs[0].shape, self.axis);
        let db = inputs[1].shape[self.axis];
        let (la, lb) = (da * inner, db * inner);
        let dispatch = if la.is_multiple_of(4) && lb.is_multiple_of(4) {
            // Rows that split on vec4 boundaries move as vec4s, on a (row chunk, row) grid.
            let params = ConcatParams {
                n: outer as u32,
                la: (la / 4) as u32,
                lb: (lb / 4) as u32,
                _pad: 0,
            };
            row_dispatch(
                gpu,
                CONCAT_VEC4,
                outputs[0].dtype,
                outer,
                (la + lb) / 4,
                &params,
            )
        } else {
            None
        };
        let dispatch = match dispatch {
            Some(d) => d,
            None => {
                let n = outputs[0].numel();
                let params = ConcatParams {
                    n: n as u32,
                    la: la as u32,
                    lb: lb as u32,
                    _pad: 0,
                };
                linear_dispatch(gpu, CONCAT, outputs[0].dtype, n, &params)
            }
        };
        Ok(KernelPlan::single(
            dispatch
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let (a, b) = (inputs[0], inputs[1]);
        let (outer, da, inner) = split_at_axis(&a.shape, self.axis);
        let db = b.shape[self.axis];
        let mut data = Vec::with_capacity(a.numel() + b.numel());
        for o in 0..outer {
            data.extend_from_slice(&a.data[o * da * inner..(o + 1) * da * inner]);
            data.extend_from_slice(&b.data[o * db * inner..(o + 1) * db * inner]);
        }
        let mut shape = a.shape.clone();
        shape[self.axis] = da + db;
        Ok(vec![HostTensor::new(shape, data)?])
    }
}

// ---------------------------------------------------------------------------------------------

/// Elements `start..end` of `axis` (non-empty, within the dim).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slice {
    pub axis: usize,
    pub start: usize,
    pub end: usize,
}

impl Op for Slice {
    fn name(&self) -> &'static str {
        "slice"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        let x = &inputs[0];
        if self.axis >= x.rank() || x.rank() > MAX_RANK {
            return Err(Error::shape(
                self.name(),
                format!(
                    "axis {} of {x}: expected rank <= {MAX_RANK} and axis < rank",
                    self.axis
                ),
            ));
        }
        let dim = x.shape[self.axis];
        if self.start >= self.end || self.end > dim {
            return Err(Error::shape(
                self.name(),
                format!(
                    "range {}..{} of axis {} (size {dim}) of {x}: expected start < end <= {dim}",
                    self.start, self.end, self.axis
                ),
            ));
        }
        let mut shape = x.shape.clone();
        shape[self.axis] = self.end - self.start;
        index_u32(self.name(), x.numel())?;
        Ok(vec![x.with_shape(shape)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let (_, dim, inner) = split_at_axis(&inputs[0].shape, self.axis);
        let (l_out, l_in, start) = (
            (self.end - self.start) * inner,
            dim * inner,
            self.start * inner,
        );
        let (entry, width) = if [l_out, l_in, start].iter().all(|l| l.is_multiple_of(4)) {
            (SLICE_VEC4, 4)
        } else {
            (SLICE, 1)
        };
        let n = outputs[0].numel() / width;
        let params = SliceParams {
            n: n as u32,
            l_out: (l_out / width) as u32,
            l_in: (l_in / width) as u32,
            start: (start / width) as u32,
        };
        Ok(KernelPlan::single(
            linear_dispatch(gpu, entry, outputs[0].dtype, n, &params)
                .bind(Bind::input(0))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        let (outer, dim, inner) = split_at_axis(&x.shape, self.axis);
        let mut data = Vec::new();
        for o in 0..outer {
            let row = o * dim * inner;
            data.extend_from_slice(&x.data[row + self.start * inner..row + self.end * inner]);
        }
        let mut shape = x.shape.clone();
        shape[self.axis] = self.end - self.start;
        Ok(vec![HostTensor::new(shape, data)?])
    }
}

// ---------------------------------------------------------------------------------------------

uniform_struct! {
    struct PermuteParams {
        n: u32,
        rank: u32,
        _pad0: u32,
        _pad1: u32,
        out_shape: [u32; 8],
        in_strides: [u32; 8],
    }
}

/// Output dim `i` is input dim `perm[i]` (rank <= 8), materialised for consumers that cannot
/// take a strided view.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Permute {
    pub perm: Vec<usize>,
}

/// Output dims as (size, input stride), with size-1 dims dropped and runs that are contiguous in
/// the input merged: NCHW -> NHWC becomes a batched 2-D transpose.
fn coalesce(shape: &[usize], perm: &[usize]) -> Vec<(usize, usize)> {
    let strides = row_major_strides(shape);
    let mut dims: Vec<(usize, usize)> = Vec::new();
    for &p in perm {
        let (size, stride) = (shape[p], strides[p]);
        if size == 1 {
            continue;
        }
        match dims.last_mut() {
            Some(last) if last.1 == size * stride => *last = (last.0 * size, stride),
            _ => dims.push((size, stride)),
        }
    }
    dims
}

/// (batch, rows, cols) if the coalesced permute is out[b, c, r] = in[b, r, c] on a contiguous
/// [batch, rows, cols] input.
fn batched_transpose(dims: &[(usize, usize)]) -> Option<(usize, usize, usize)> {
    let (lead, tail) = dims.split_at(dims.len().checked_sub(2)?);
    let ((cols, unit), (rows, row_stride)) = (tail[0], tail[1]);
    if unit != 1 || row_stride != cols {
        return None;
    }
    match lead {
        [] => Some((1, rows, cols)),
        [(batch, stride)] if *stride == rows * cols => Some((*batch, rows, cols)),
        _ => None,
    }
}

impl Op for Permute {
    fn name(&self) -> &'static str {
        "permute"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        let x = &inputs[0];
        let rank = x.rank();
        let mut seen = [false; MAX_RANK];
        let valid = rank <= MAX_RANK
            && self.perm.len() == rank
            && self
                .perm
                .iter()
                .all(|&p| p < rank && !std::mem::replace(&mut seen[p], true));
        if !valid {
            return Err(Error::shape(
                self.name(),
                format!(
                    "perm {:?} must be a permutation of 0..{rank} for {x} (rank <= {MAX_RANK})",
                    self.perm
                ),
            ));
        }
        index_u32(self.name(), x.numel())?;
        let shape: Vec<usize> = self.perm.iter().map(|&p| x.shape[p]).collect();
        Ok(vec![x.with_shape(shape)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let dims = coalesce(&inputs[0].shape, &self.perm);
        let dtype = outputs[0].dtype;
        if let Some((batch, rows, cols)) = batched_transpose(&dims) {
            if rows.is_multiple_of(4) && cols.is_multiple_of(4) {
                let params = TransposeParams {
                    batch: batch as u32,
                    rows: rows as u32,
                    cols: cols as u32,
                    _pad: 0,
                };
                let blocks = batch * (rows / 4) * (cols / 4);
                return Ok(KernelPlan::single(
                    linear_dispatch(gpu, TRANSPOSE4X4, dtype, blocks, &params)
                        .bind(Bind::input(0))
                        .bind(Bind::output(0)),
                ));
            }
        }
        let n = outputs[0].numel();
        let sizes: Vec<usize> = dims.iter().map(|d| d.0).collect();
        let strides: Vec<usize> = dims.iter().map(|d| d.1).collect();
        let params = PermuteParams {
            n: n as u32,
            rank: dims.len() as u32,
            _pad0: 0,
            _pad1: 0,
            out_shape: pack8(&sizes),
            in_strides: pack8(&strides),
        };
        Ok(KernelPlan::single(
            linear_dispatch(gpu, PERMUTE, dtype, n, &params)
                .bind(Bind::input(0))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        let strides = row_major_strides(&x.shape);
        let out_shape: Vec<usize> = self.perm.iter().map(|&p| x.shape[p]).collect();
        let out = HostTensor::from_fn(out_shape.clone(), |i| {
            let (mut rem, mut src) = (i, 0);
            for d in (0..out_shape.len()).rev() {
                src += (rem % out_shape[d]) * strides[self.perm[d]];
                rem /= out_shape[d];
            }
            x.data[src]
        });
        Ok(vec![out])
    }
}

// ---------------------------------------------------------------------------------------------

/// Storage cast between f32 and f16 (round to nearest even; overflow gives inf, NaN stays NaN).
/// Runs on adapters without SHADER_F16: both sides travel as u32 bit patterns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cast {
    pub to: DType,
}

impl Op for Cast {
    fn name(&self) -> &'static str {
        "cast"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        let x = &inputs[0];
        float_dtype(self.name(), x, "input")?;
        if self.to == DType::U32 {
            return Err(Error::shape(
                self.name(),
                format!("target must be f32 or f16, found u32 (input {x})"),
            ));
        }
        index_u32(self.name(), x.numel())?;
        Ok(vec![TensorDesc::new(x.shape.clone(), self.to)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let from = inputs[0].dtype;
        let n = inputs[0].numel();
        let (entry, words) = match (from, self.to) {
            (DType::F32, DType::F16) => (CAST_F32_F16, n.div_ceil(2)),
            (DType::F16, DType::F32) => (CAST_F16_F32, n.div_ceil(2)),
            _ => (COPY_WORDS, inputs[0].bytes().div_ceil(4) as usize),
        };
        let params = CastParams {
            n: n as u32,
            words: words as u32,
            _pad0: 0,
            _pad1: 0,
        };
        // The f32 instantiation: these entry points use no `elem`, so no SHADER_F16 is needed.
        Ok(KernelPlan::single(
            linear_dispatch(gpu, entry, DType::F32, words, &params)
                .bind(Bind::input(0))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        Ok(vec![inputs[0].rounded(self.to)])
    }
}

// ---------------------------------------------------------------------------------------------

/// Embedding lookup: ids (u32, any rank) and a table [V, D] -> ids.shape + [D], in the table's
/// dtype. An id >= V yields a zero row (it never reads out of bounds); so does the CPU reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EmbeddingGather;

impl Op for EmbeddingGather {
    fn name(&self) -> &'static str {
        "embedding_gather"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 2)?;
        let (ids, table) = (&inputs[0], &inputs[1]);
        if ids.dtype != DType::U32 || ids.rank() == 0 || ids.rank() >= MAX_RANK {
            return Err(Error::shape(
                self.name(),
                format!("ids: expected u32 of rank 1..{MAX_RANK} ([B, T]), found {ids}"),
            ));
        }
        float_dtype(self.name(), table, "table")?;
        if table.rank() != 2 {
            return Err(Error::shape(
                self.name(),
                format!("table: expected [V, D], found {table}"),
            ));
        }
        let mut shape = ids.shape.clone();
        shape.push(table.shape[1]);
        let out = TensorDesc::new(shape, table.dtype);
        index_u32(self.name(), out.numel().max(table.numel()))?;
        Ok(vec![out])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let table = &inputs[1];
        let d = table.shape[1];
        let (entry, width) = if d.is_multiple_of(4) {
            (GATHER_VEC4, 4)
        } else {
            (GATHER, 1)
        };
        let n = outputs[0].numel() / width;
        let params = GatherParams {
            n: n as u32,
            d: (d / width) as u32,
            vocab: table.shape[0] as u32,
            _pad: 0,
        };
        Ok(KernelPlan::single(
            linear_dispatch(gpu, entry, table.dtype, n, &params)
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let (ids, table) = (inputs[0], inputs[1]);
        let (v, d) = (table.shape[0], table.shape[1]);
        let mut data = Vec::with_capacity(ids.numel() * d);
        for &id in &ids.data {
            let id = id as usize;
            if id < v {
                data.extend_from_slice(&table.data[id * d..(id + 1) * d]);
            } else {
                data.extend(std::iter::repeat_n(0.0, d));
            }
        }
        let mut shape = ids.shape.clone();
        shape.push(d);
        Ok(vec![HostTensor::new(shape, data)?])
    }
}

// ---------------------------------------------------------------------------------------------

/// Mean over tokens: x [B, T, D] -> [B, D]. With a second input, a mask [B, T] in x's dtype
/// (1 = keep), it is sentence-transformers mean pooling: sum(x * m) / max(sum(m), 1e-9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MeanTokens;

impl Op for MeanTokens {
    fn name(&self) -> &'static str {
        "mean_tokens"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        if !(1..=2).contains(&inputs.len()) {
            return Err(Error::shape(
                self.name(),
                format!(
                    "expects x [B, T, D] and an optional mask [B, T], got {} inputs",
                    inputs.len()
                ),
            ));
        }
        let dtype = common_dtype(self.name(), inputs)?;
        let x = &inputs[0];
        float_dtype(self.name(), x, "x")?;
        if x.rank() != 3 {
            return Err(Error::shape(
                self.name(),
                format!("x: expected [B, T, D], found {x}"),
            ));
        }
        if let Some(m) = inputs.get(1) {
            if m.shape != x.shape[..2] {
                return Err(Error::shape(
                    self.name(),
                    format!("mask: expected {:?}, found {m}", &x.shape[..2]),
                ));
            }
        }
        index_u32(self.name(), x.numel())?;
        Ok(vec![TensorDesc::new([x.shape[0], x.shape[2]], dtype)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let x = &inputs[0];
        let params = MeanParams {
            b: x.shape[0] as u32,
            t: x.shape[1] as u32,
            d: x.shape[2] as u32,
            _pad: 0,
        };
        let n = outputs[0].numel();
        let entry = if inputs.len() == 2 {
            MEAN_TOKENS_MASKED
        } else {
            MEAN_TOKENS
        };
        let mut d = linear_dispatch(gpu, entry, x.dtype, n, &params).bind(Bind::input(0));
        if inputs.len() == 2 {
            d = d.bind(Bind::input(1));
        }
        Ok(KernelPlan::single(d.bind(Bind::output(0))))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        let (b, t, d) = (x.shape[0], x.shape[1], x.shape[2]);
        let mask = |bi: usize, ti: usize| inputs.get(1).map_or(1.0, |m| m.data[bi * t + ti]);
        let mut out = HostTensor::zeros([b, d]);
        for bi in 0..b {
            let weight: f32 = (0..t).map(|ti| mask(bi, ti)).sum();
            let denom = if inputs.len() == 2 {
                weight.max(1e-9)
            } else {
                t as f32
            };
            for di in 0..d {
                let sum: f32 = (0..t)
                    .map(|ti| x.data[(bi * t + ti) * d + di] * mask(bi, ti))
                    .sum();
                out.data[bi * d + di] = sum / denom;
            }
        }
        Ok(vec![out])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: 2.0 * inputs[0].numel() as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}

// ---------------------------------------------------------------------------------------------

uniform_struct! {
    struct TimestepParams {
        b: u32,
        dim: u32,
        half: u32,
        cos_first: u32,
        coef: f32,
        scale: f32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// Sinusoidal timestep embedding: timesteps [B] (f32) -> [B, dim] in `dtype` storage.
///
/// With half = dim / 2 and f_j = exp(-ln(max_period) * j / (half - freq_shift)) for j < half,
/// the row is `[cos(a), sin(a)]` if `cos_first`, else `[sin(a), cos(a)]`, where
/// a_j = scale * t * f_j; an odd dim puts a 0 in the last column.
/// - ADM / openaimodel `timestep_embedding`: [`TimestepEmbedding::adm`] (cos first, shift 0).
/// - diffusers `get_timestep_embedding(t, dim, flip_sin_to_cos, downscale_freq_shift, scale,
///   max_period)`: [`TimestepEmbedding::diffusers`]; `flip_sin_to_cos = true` is `cos_first`.
///   (Its function default is shift 1, sin first; SD's UNet uses flip = true, shift = 0.)
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimestepEmbedding {
    pub dim: usize,
    pub max_period: f32,
    pub cos_first: bool,
    pub freq_shift: f32,
    pub scale: f32,
    pub dtype: DType,
}

impl TimestepEmbedding {
    pub fn adm(dim: usize) -> Self {
        TimestepEmbedding {
            dim,
            max_period: 10000.0,
            cos_first: true,
            freq_shift: 0.0,
            scale: 1.0,
            dtype: DType::F32,
        }
    }

    pub fn diffusers(dim: usize, flip_sin_to_cos: bool, downscale_freq_shift: f32) -> Self {
        TimestepEmbedding {
            cos_first: flip_sin_to_cos,
            freq_shift: downscale_freq_shift,
            ..Self::adm(dim)
        }
    }

    /// -ln(max_period) / (half - shift), the exponent step between frequencies.
    fn coef(&self) -> f64 {
        let half = (self.dim / 2) as f64;
        if half == 0.0 {
            return 0.0;
        }
        -(self.max_period as f64).ln() / (half - self.freq_shift as f64)
    }

    /// The embedding of one timestep, in f64 (the reference the f32 kernel approximates).
    pub fn row(&self, t: f32) -> Vec<f32> {
        let half = self.dim / 2;
        let mut row = vec![0.0; self.dim];
        for j in 0..half {
            let a = self.scale as f64 * t as f64 * (self.coef() * j as f64).exp();
            let (first, second) = if self.cos_first {
                (a.cos(), a.sin())
            } else {
                (a.sin(), a.cos())
            };
            row[j] = first as f32;
            row[half + j] = second as f32;
        }
        row
    }
}

impl Op for TimestepEmbedding {
    fn name(&self) -> &'static str {
        "timestep_embedding"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        let t = &inputs[0];
        if t.rank() != 1 || t.dtype != DType::F32 {
            return Err(Error::shape(
                self.name(),
                format!("timesteps: expected [B] f32, found {t}"),
            ));
        }
        let half = (self.dim / 2) as f32;
        let bad_param = self.dim == 0
            || self.dtype == DType::U32
            || self.max_period <= 0.0
            || (half > 0.0 && half - self.freq_shift <= 0.0);
        if bad_param {
            return Err(Error::shape(
                self.name(),
                format!(
                    "expected dim >= 1, max_period > 0, dim / 2 > freq_shift and f32/f16 output, found {self:?}"
                ),
            ));
        }
        let out = TensorDesc::new([t.shape[0], self.dim], self.dtype);
        index_u32(self.name(), out.numel())?;
        Ok(vec![out])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let params = TimestepParams {
            b: inputs[0].shape[0] as u32,
            dim: self.dim as u32,
            half: (self.dim / 2) as u32,
            cos_first: self.cos_first as u32,
            coef: self.coef() as f32,
            scale: self.scale,
            _pad0: 0,
            _pad1: 0,
        };
        let n = outputs[0].numel();
        Ok(KernelPlan::single(
            linear_dispatch(gpu, TIMESTEP_EMBEDDING, self.dtype, n, &params)
                .bind(Bind::input(0))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let t = inputs[0];
        let data = t.data.iter().flat_map(|&v| self.row(v)).collect();
        Ok(vec![HostTensor::new([t.numel(), self.dim], data)?])
    }

    fn cost(&self, _: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            // exp + multiply + range reduction + sin or cos, counted as ~8 flops per output.
            flops: 8.0 * outputs[0].numel() as f64,
            bytes: outputs[0].bytes() as f64,
        }
    }
}

// ---------------------------------------------------------------------------------------------

/// ADM `use_scale_shift_norm`: y = x * (1 + scale) + shift with emb = [scale | shift] of shape
/// [B, 2C], broadcast over spatial dims. `clip = false`: x is [B, C, *spatial];
/// `clip = true`: x is [B, F, C, *spatial] and every frame of clip b uses emb row b.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScaleShift {
    pub clip: bool,
}

impl ScaleShift {
    /// (batch, frames, channels, spatial) of x.
    fn layout(&self, x: &[usize]) -> (usize, usize, usize, usize) {
        let c_axis = if self.clip { 2 } else { 1 };
        let frames = if self.clip { x[1] } else { 1 };
        (x[0], frames, x[c_axis], x[c_axis + 1..].iter().product())
    }
}

impl Op for ScaleShift {
    fn name(&self) -> &'static str {
        "scale_shift"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 2)?;
        common_dtype(self.name(), inputs)?;
        let (x, emb) = (&inputs[0], &inputs[1]);
        float_dtype(self.name(), x, "x")?;
        let min_rank = if self.clip { 3 } else { 2 };
        let what = if self.clip {
            "[B, F, C, ..]"
        } else {
            "[B, C, ..]"
        };
        if x.rank() < min_rank || x.rank() > MAX_RANK {
            return Err(Error::shape(
                self.name(),
                format!("x: expected {what} (rank {min_rank}..={MAX_RANK}), found {x}"),
            ));
        }
        let (b, _, c, _) = self.layout(&x.shape);
        if emb.shape != [b, 2 * c] {
            return Err(Error::shape(
                self.name(),
                format!("emb: expected [{b}, {}] for x {x}, found {emb}", 2 * c),
            ));
        }
        index_u32(self.name(), x.numel())?;
        Ok(vec![x.clone()])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let x = &inputs[0];
        let (_, frames, c, spatial) = self.layout(&x.shape);
        let (entry, width) = if spatial.is_multiple_of(4) {
            (SCALE_SHIFT_VEC4, 4)
        } else {
            (SCALE_SHIFT, 1)
        };
        let n = x.numel() / width;
        let params = ScaleShiftParams {
            n: n as u32,
            c: c as u32,
            s: spatial as u32,
            g: frames as u32,
        };
        Ok(KernelPlan::single(
            linear_dispatch(gpu, entry, x.dtype, n, &params)
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let (x, emb) = (inputs[0], inputs[1]);
        let (_, frames, c, spatial) = self.layout(&x.shape);
        let out = HostTensor::from_fn(x.shape.clone(), |i| {
            let ch = i / spatial;
            let (ci, bi) = (ch % c, ch / (c * frames));
            let scale = emb.data[bi * 2 * c + ci];
            let shift = emb.data[bi * 2 * c + c + ci];
            x.data[i] * (1.0 + scale) + shift
        });
        Ok(vec![out])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: 2.0 * inputs[0].numel() as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}
