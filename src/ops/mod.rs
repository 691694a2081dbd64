//! Op families. Each file holds one family: its shape rule (`Op::infer`), its kernel launch
//! (`Op::plan`, naming WGSL entry points in `shaders/<family>.wgsl`) and a plain Rust CPU reference
//! (`Op::cpu`). The graph executor schedules ops (`graph::run_op` runs one on the GPU eagerly);
//! `run_cpu` runs one op's CPU reference.
//!
//! Conventions every kernel follows:
//! - binding 0 is `var<uniform> p: Params` (bound with a dynamic offset into the graph's uniform
//!   arena); storage bindings follow from 1 in the order of `Dispatch::bindings`, inputs as
//!   `var<storage, read>`, outputs and scratch as `var<storage, read_write>`;
//! - each entry point is declared once, next to its op, as a [`contract::Kernel`] (its `Params`
//!   type, defined with `uniform_struct!`, and the access of each binding), and dispatched through
//!   that declaration; `tests/contract.rs` checks every declaration against the WGSL with naga;
//! - an op whose inputs depend on its configuration (optional bias, fused residual, ...) declares
//!   them by role ([`inputs`]: `ConvInputs`, `AttentionInputs`, ...) and numbers them in its
//!   `input_slots` alone; `infer`, `plan` and `cpu` read them by role, absent ones bind a present
//!   input in their place (the kernel's flags keep it unread), and graphs add such an op through
//!   its `with_inputs` (or the roles' `positional`), so no other code computes a position;
//! - shapes travel in the uniform block, never in the shader text; override constants specialise
//!   (workgroup size, tile sizes, fused activation);
//! - storage uses the `elem`/`elem4` aliases (f32 or f16) and arithmetic is f32;
//! - a kernel guards every access itself (shaders are compiled without bounds-check transforms);
//! - grids wider than `max_compute_workgroups_per_dimension` are folded into y and z with [`grid`].
//!
//! Activation layout: images are NCHW; clips are [B, F, C, H, W] (frames outer), so a per-frame
//! spatial op sees plain NCHW with N = B*F, the temporal ops stride over F, and a reshape between
//! the two views is free.

use std::fmt::Debug;

use crate::error::{Error, Result};
use crate::gpu::{BindingKind, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

pub mod attention;
pub mod ccl;
pub mod contract;
pub mod conv;
pub mod elementwise;
pub mod flow;
pub mod inputs;
pub mod keypoints;
pub mod matmul;
pub mod norm;
pub mod pick_snap;
pub mod random;
pub mod region_match;
pub mod sampler;
pub mod tensor;
pub mod turn_match;

/// Where a storage binding's buffer comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slot {
    Input(usize),
    Output(usize),
    /// A temporary the op asked for in `KernelPlan::scratch`, live only during the op.
    Scratch(usize),
    /// A buffer the op asked for in `KernelPlan::persistent`, kept as long as the executable.
    Persistent(usize),
}

/// The buffer behind one storage binding. Its access (read-only or read-write) is not chosen
/// here but declared with the kernel ([`contract::Kernel`]), which the WGSL is checked against.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Bind {
    pub slot: Slot,
    /// Byte range within the slot's tensor, for binding part of a tensor over the binding limit.
    /// The start must be a multiple of `min_storage_buffer_offset_alignment`.
    pub range: Option<(u64, u64)>,
}

impl Bind {
    pub fn input(i: usize) -> Bind {
        Bind {
            slot: Slot::Input(i),
            range: None,
        }
    }

    pub fn output(i: usize) -> Bind {
        Bind {
            slot: Slot::Output(i),
            range: None,
        }
    }

    pub fn scratch(i: usize) -> Bind {
        Bind {
            slot: Slot::Scratch(i),
            range: None,
        }
    }

    pub fn persistent(i: usize) -> Bind {
        Bind {
            slot: Slot::Persistent(i),
            range: None,
        }
    }

    /// Binds bytes `[offset, offset + size)` of the slot only.
    pub fn range(mut self, offset: u64, size: u64) -> Bind {
        self.range = Some((offset, size));
        self
    }
}

/// One compute dispatch of a kernel, made by [`contract::Kernel::dispatch`].
#[derive(Debug, Clone)]
pub struct Dispatch {
    pub shader: &'static str,
    pub entry: &'static str,
    pub dtype: DType,
    pub constants: Vec<(String, f64)>,
    pub params: Vec<u8>,
    /// Access of storage bindings 1.. as the kernel declares them; the pipeline layout uses these.
    pub binding_kinds: &'static [BindingKind],
    pub bindings: Vec<Bind>,
    pub workgroups: [u32; 3],
    /// Sub-kernel name for the profiler table ("stats", "apply"); the op name is prefixed.
    pub label: Option<&'static str>,
}

impl Dispatch {
    pub fn bind(mut self, bind: Bind) -> Self {
        self.bindings.push(bind);
        self
    }

    pub fn constant(mut self, name: &str, value: f64) -> Self {
        self.constants.push((name.to_string(), value));
        self
    }

    pub fn workgroups(mut self, workgroups: [u32; 3]) -> Self {
        self.workgroups = workgroups;
        self
    }

    pub fn label(mut self, label: &'static str) -> Self {
        self.label = Some(label);
        self
    }

    /// Errors unless the op bound one buffer per declared binding and bound none of its inputs
    /// read-write (a kernel must not write a tensor another op may still read).
    pub fn check_bindings(&self) -> std::result::Result<(), String> {
        let (shader, entry) = (self.shader, self.entry);
        if self.bindings.len() != self.binding_kinds.len() {
            return Err(format!(
                "{shader}.wgsl::{entry} declares {} storage bindings, the op bound {}",
                self.binding_kinds.len(),
                self.bindings.len()
            ));
        }
        for (i, (b, kind)) in self.bindings.iter().zip(self.binding_kinds).enumerate() {
            if let (Slot::Input(input), BindingKind::ReadWrite) = (b.slot, kind) {
                return Err(format!(
                    "{shader}.wgsl::{entry} binding {} is read-write, the op bound input {input} there",
                    i + 1
                ));
            }
        }
        Ok(())
    }
}

/// Every kernel entry point the ops dispatch, as each op family declares them: what
/// `tests/contract.rs` checks the WGSL against.
pub fn kernels() -> impl Iterator<Item = &'static contract::KernelContract> {
    [
        attention::KERNELS,
        ccl::KERNELS,
        conv::KERNELS,
        conv::winograd::KERNELS,
        elementwise::KERNELS,
        flow::KERNELS,
        keypoints::KERNELS,
        matmul::KERNELS,
        norm::KERNELS,
        pick_snap::KERNELS,
        random::KERNELS,
        region_match::KERNELS,
        sampler::KERNELS,
        tensor::KERNELS,
        turn_match::KERNELS,
    ]
    .into_iter()
    .flatten()
}

/// What an op needs from the executor: temporaries (bytes each), buffers it keeps, and its
/// dispatches, in order.
#[derive(Debug, Clone, Default)]
pub struct KernelPlan {
    pub scratch: Vec<u64>,
    /// Buffers (bytes each) the executable keeps for the op across runs ([`Slot::Persistent`]).
    pub persistent: Vec<u64>,
    /// Dispatches that derive persistent buffers from the op's inputs (a weight transform):
    /// run once when the executable is built where every input they bind is a graph constant,
    /// else before `dispatches` on every run.
    pub setup: Vec<Dispatch>,
    pub dispatches: Vec<Dispatch>,
}

impl KernelPlan {
    pub fn single(dispatch: Dispatch) -> Self {
        KernelPlan {
            dispatches: vec![dispatch],
            ..KernelPlan::default()
        }
    }
}

/// Work of one op, for the profiler's GFLOP/s and GB/s columns.
#[derive(Debug, Clone, Copy, Default)]
pub struct Cost {
    pub flops: f64,
    pub bytes: f64,
}

impl Cost {
    /// Bytes read and written once each, no flops.
    pub fn memory(inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: 0.0,
            bytes: inputs.iter().chain(outputs).map(|d| d.bytes() as f64).sum(),
        }
    }
}

/// An op: shape rule, GPU plan and CPU reference.
pub trait Op: Debug + Send + Sync {
    /// Family-level name for errors and the profiler ("matmul", "conv2d", ...).
    fn name(&self) -> &'static str;

    /// Shape rule: output descriptors from input descriptors, or an error naming the mismatch.
    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>>;

    /// Kernel launches for these (already inferred) shapes on this device.
    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan>;

    /// Plain Rust reference, f32 throughout.
    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>>;

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost::memory(inputs, outputs)
    }
}

/// Errors unless exactly `n` inputs were given.
pub fn expect_inputs(op: &str, inputs: &[TensorDesc], n: usize) -> Result<()> {
    if inputs.len() != n {
        return Err(Error::shape(
            op,
            format!("expects {n} inputs, got {}", inputs.len()),
        ));
    }
    Ok(())
}

/// Errors unless all inputs share one dtype; returns it.
/// (B, H, W) of the inputs of the ops that read a clip's first and last frames
/// ([`turn_match`], [`pick_snap`]): `first` and `last` images [B, 3, H, W] of one shape, then a
/// row of `cols` per clip (`what` names the columns in the error), and a search window of
/// `radius` pixels whose side (`side`) fits the kernel's `max_side`.
pub fn frame_pair_dims(
    op: &str,
    inputs: &[TensorDesc],
    (cols, what): (usize, &str),
    (radius, side, max_side): (f32, usize, usize),
) -> Result<(usize, usize, usize)> {
    let f = &inputs[0];
    if f.rank() != 4 || f.shape[1] != 3 || f.shape.contains(&0) {
        return Err(Error::shape(
            op,
            format!("first: expected images [B, 3, H, W], found {f}"),
        ));
    }
    if inputs[1].shape != f.shape {
        return Err(Error::shape(
            op,
            format!(
                "last: expected {:?} like first, found {}",
                f.shape, inputs[1]
            ),
        ));
    }
    if inputs[2].shape != [f.shape[0], cols] {
        return Err(Error::shape(
            op,
            format!(
                "{what}: expected [{}, {cols}], found {}",
                f.shape[0], inputs[2]
            ),
        ));
    }
    if radius.is_nan() || radius <= 0.0 || side > max_side {
        return Err(Error::shape(
            op,
            format!(
                "radius: expected in (0, {}) pixels, found {radius}",
                max_side / 2 - 1
            ),
        ));
    }
    Ok((f.shape[0], f.shape[2], f.shape[3]))
}

pub fn common_dtype(op: &str, inputs: &[TensorDesc]) -> Result<DType> {
    let dtype = inputs.first().map(|d| d.dtype).unwrap_or(DType::F32);
    if let Some(d) = inputs.iter().find(|d| d.dtype != dtype) {
        return Err(Error::shape(
            op,
            format!(
                "all inputs must share one storage dtype: {} vs {}",
                dtype.name(),
                d.dtype.name()
            ),
        ));
    }
    Ok(dtype)
}

/// Folds `workgroups` into a grid that respects the per-dimension limit. Kernels recover the
/// linear index as `wg.x + wg.y * nwg.x + wg.z * nwg.x * nwg.y` and skip indices past the end.
pub fn grid(gpu: &Gpu, workgroups: u64) -> [u32; 3] {
    let limit = gpu.limits.max_compute_workgroups_per_dimension.max(1) as u64;
    let n = workgroups.max(1);
    if n <= limit {
        return [n as u32, 1, 1];
    }
    let y = n.div_ceil(limit);
    if y <= limit {
        return [n.div_ceil(y) as u32, y as u32, 1];
    }
    let z = y.div_ceil(limit);
    let per_z = n.div_ceil(z);
    let yy = per_z.div_ceil(limit);
    [per_z.div_ceil(yy) as u32, yy as u32, z as u32]
}

/// Runs one op's CPU reference after checking its shape rule, all inputs taken as f32.
pub fn run_cpu(op: &dyn Op, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
    let dtypes = vec![DType::F32; inputs.len()];
    run_cpu_typed(op, inputs, &dtypes)
}

/// Runs one op's CPU reference after checking its shape rule with the inputs' storage dtypes
/// (index inputs are `DType::U32`; the host data is f32 either way).
pub fn run_cpu_typed(
    op: &dyn Op,
    inputs: &[&HostTensor],
    dtypes: &[DType],
) -> Result<Vec<HostTensor>> {
    let descs: Vec<_> = inputs
        .iter()
        .zip(dtypes.iter().chain(std::iter::repeat(&DType::F32)))
        .map(|(t, d)| t.desc(*d))
        .collect();
    let expect = op.infer(&descs)?;
    let outs = op.cpu(inputs)?;
    for (o, d) in outs.iter().zip(&expect) {
        if o.shape != d.shape {
            return Err(Error::shape(
                op.name(),
                format!("CPU reference gave {:?}, shape rule {:?}", o.shape, d.shape),
            ));
        }
    }
    Ok(outs)
}
